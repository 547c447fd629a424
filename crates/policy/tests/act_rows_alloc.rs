//! `PolicySet::act_rows` on a stacked set allocates nothing once warm: a
//! counting global allocator (this binary's own: `#[global_allocator]` is
//! per binary, hence a file of its own) counts this thread's allocations
//! over warm calls at batch 1 and a few rows, with the set's prior and with
//! a belief. The counter is per thread, so the test harness's other
//! threads do not disturb it.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use candle_core::Device;
use legible_head::{Belief, LegibilityInputs, Prior};
use legible_policy::{ActRows, PolicySet, RowPrior, States};

struct Counting;

thread_local! {
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: every call is forwarded to `System` unchanged; the counter is a
// const-initialised thread-local `Cell` without a destructor, whose access
// does not allocate.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        // SAFETY: the caller's contract is `System.alloc`'s.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> usize {
    ALLOCS.with(|c| c.get())
}

#[test]
fn warm_act_rows_calls_allocate_nothing() {
    let dir = legible_testing::models().join("cartpole-targets");
    let set = PolicySet::load(&dir.join("set.toml"), &Device::Cpu).unwrap();
    let states = legible_testing::npy(&dir.join("states.npy"));
    let all = states.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let head = set.head(None).unwrap();
    let belief = Belief::from_probs(&[0.1, 0.2, 0.3, 0.4]).unwrap();
    let log_p = [belief.log_p.clone(), belief.log_p.clone(), belief.log_p.clone()].concat();
    for rows in [1usize, 3] {
        let dims = [rows, 4];
        let pursued = vec![2usize; rows];
        let mut out = ActRows::default();
        let call = |i: usize, out: &mut ActRows, prior: RowPrior<'_>| {
            let x = &all[(i % 60) * 4..(i % 60 + rows) * 4];
            set.act_rows(States::F32(x, &dims), &pursued, prior, &head, out)
                .unwrap();
        };
        let beliefs = RowPrior::Log(&log_p[..rows * 4]);
        for i in 0..10 {
            call(i, &mut out, RowPrior::Set);
            call(i, &mut out, beliefs);
        }
        // The counter sees this thread's allocations.
        let before = allocations();
        drop(std::hint::black_box(Vec::<u8>::with_capacity(8)));
        assert_eq!(allocations() - before, 1, "the counting allocator counts");
        let before = allocations();
        for i in 0..1000 {
            call(i, &mut out, RowPrior::Set);
            call(i, &mut out, beliefs);
        }
        let during = allocations() - before;
        assert_eq!(
            during, 0,
            "{during} allocations in 2000 warm calls of {rows} rows"
        );

        // And the values are the tensor path's: q_values, then legibility
        // with the belief as the prior.
        let x = &all[..rows * 4];
        set.act_rows(States::F32(x, &dims), &pursued, beliefs, &head, &mut out)
            .unwrap();
        let q = set.q_values(States::F32(x, &dims)).unwrap();
        let want_q = q.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(out.q_values, want_q);
        assert_eq!(out.dims, (rows, 4, 2));
        let bs = vec![belief.clone(); rows];
        let want = head
            .compute(&LegibilityInputs::new(&q, &pursued).prior(Prior::Beliefs(&bs)))
            .unwrap();
        let flat = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(out.head.action_probs, flat(&want.action_probs));
        assert_eq!(out.head.posterior, flat(&want.posterior));
        assert_eq!(out.head.q_leg, flat(&want.q_leg));
        assert_eq!(out.head.legible_action, want.legible_action);
        assert_eq!(out.head.greedy_action, want.greedy_action);
    }
}
