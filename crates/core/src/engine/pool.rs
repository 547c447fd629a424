//! A small pool of helper threads that spin between jobs.
//!
//! The engine's parallel work comes in calls of tens of microseconds (the
//! row blocks of one batch). rayon parks idle workers, and waking a parked
//! thread in a virtual machine took longer than the work: splitting a 52 us
//! stacked-MLP call in two across rayon's pool made it 71 us. Helpers here
//! spin for a while after each job (`SPIN`, `LEGIBLE_SPIN_US`), so a
//! caller that runs batch after batch (a benchmark, a busy server) hands
//! work over through one atomic store; a helper that has been idle longer
//! parks and costs one wake-up, as rayon would.
//!
//! One caller at a time: a call that finds the pool busy (another thread's
//! batch) runs its parts itself. A share its helper has not started by the
//! time the caller finishes its own (the helper parked, or descheduled on
//! a busy or 2-vCPU machine) is taken back and run by the caller, so a
//! split call never waits for a thread that is not running: at worst it
//! takes what one thread takes.

use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::Thread;
use std::time::{Duration, Instant};

/// How long a helper spins for the next job before it parks.
const SPIN: Duration = Duration::from_micros(300);

const IDLE: usize = 0;
const READY: usize = 1;
const DONE: usize = 2;
/// A helper claimed its READY job (compare-and-swap from READY).
const RUNNING: usize = 3;

/// The parts `[lo, hi)` of one call, with the call's closure.
#[derive(Clone, Copy)]
struct Job {
    // Lifetime erased: `run` does not return before every helper it gave a
    // job to has set DONE, so the closure outlives every use.
    f: &'static (dyn Fn(usize) + Sync),
    lo: usize,
    hi: usize,
}

/// One cache-line pair of its own: a spinning helper polls `state`, and
/// anything the caller writes on the same line (another heap object placed
/// next to it) would be pulled away from the caller on every poll.
#[repr(align(128))]
struct Slot {
    state: AtomicUsize,
    /// Set by the helper just before it parks, cleared when it wakes.
    parked: AtomicBool,
    panicked: AtomicBool,
    job: UnsafeCell<Option<Job>>,
    thread: OnceLock<Thread>,
}

// SAFETY: `job` is written only by the caller while `state` is IDLE (the
// helper does not read it then) and read only by the helper after it sees
// READY (Acquire, pairing with the caller's Release store).
unsafe impl Sync for Slot {}

/// Helper threads that spin between jobs, for [`super::threads`]'
/// parallel calls; one process-wide instance ([`Pool::global`]).
pub struct Pool {
    slots: Vec<Arc<Slot>>,
    busy: AtomicBool,
    spin: Duration,
}

impl Pool {
    /// The pool with `helpers` helper threads, started on first use.
    pub fn global(helpers: usize) -> &'static Pool {
        static POOL: OnceLock<Pool> = OnceLock::new();
        POOL.get_or_init(|| Pool::new(helpers))
    }

    fn new(helpers: usize) -> Pool {
        let spin = std::env::var("LEGIBLE_SPIN_US")
            .ok()
            .and_then(|v| v.trim().parse().ok())
            .map(Duration::from_micros)
            .unwrap_or(SPIN);
        let slots: Vec<Arc<Slot>> = (0..helpers)
            .map(|_| {
                Arc::new(Slot {
                    state: AtomicUsize::new(IDLE),
                    parked: AtomicBool::new(false),
                    panicked: AtomicBool::new(false),
                    job: UnsafeCell::new(None),
                    thread: OnceLock::new(),
                })
            })
            .collect();
        let mut started = Vec::new();
        for (i, slot) in slots.iter().enumerate() {
            let s = Arc::clone(slot);
            let spawned = std::thread::Builder::new()
                .name(format!("legible-helper-{i}"))
                .spawn(move || helper(&s, spin));
            match spawned {
                Ok(h) => {
                    let _ = slot.thread.set(h.thread().clone());
                    started.push(Arc::clone(slot));
                }
                // Without the thread the pool is just smaller.
                Err(_) => break,
            }
        }
        Pool {
            slots: started,
            busy: AtomicBool::new(false),
            spin,
        }
    }

    /// Threads a call can use: the helpers and the caller.
    pub fn threads(&self) -> usize {
        self.slots.len() + 1
    }

    /// `f(i)` for every `i` in `0..parts`, over up to `threads` threads
    /// (the caller included), in contiguous shares; returns once all ran.
    pub fn run(&self, parts: usize, threads: usize, f: &(dyn Fn(usize) + Sync)) {
        let threads = threads.min(self.threads()).min(parts);
        if threads <= 1 || self.busy.swap(true, Ordering::Acquire) {
            (0..parts).for_each(f);
            return;
        }
        let share = parts.div_ceil(threads);
        // SAFETY: see `Job::f`; below, every slot used is either taken back
        // before its helper claimed it (never read) or waited for to DONE.
        let erased: &'static (dyn Fn(usize) + Sync) = unsafe { std::mem::transmute(f) };
        let mut used = 0;
        for (t, slot) in self.slots.iter().enumerate().take(threads - 1) {
            let lo = share * (t + 1);
            if lo >= parts {
                break;
            }
            // SAFETY: the slot is IDLE (we own the pool), so the helper is
            // not reading `job`.
            unsafe {
                *slot.job.get() = Some(Job {
                    f: erased,
                    lo,
                    hi: (lo + share).min(parts),
                })
            };
            // SeqCst, with the helper's `parked` store and state re-check:
            // one of the two sees the other.
            slot.state.store(READY, Ordering::SeqCst);
            if slot.parked.load(Ordering::SeqCst) {
                if let Some(th) = slot.thread.get() {
                    th.unpark();
                }
            }
            used += 1;
        }
        // The helpers hold `erased` until they report DONE: a panic in the
        // caller's share must not unwind past the wait below.
        let own = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            (0..share.min(parts)).for_each(f);
        }));
        let mut panicked = false;
        for slot in &self.slots[..used] {
            // Not started yet: take it back (the helper only reads the job
            // after winning READY -> RUNNING) and run it here.
            if slot
                .state
                .compare_exchange(READY, IDLE, Ordering::Acquire, Ordering::Relaxed)
                .is_ok()
            {
                // SAFETY: the slot left READY through our swap, so the
                // helper will not read `job`; we wrote it above.
                let job = unsafe { (*slot.job.get()).expect("a READY slot holds a job") };
                let ok = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    (job.lo..job.hi).for_each(job.f);
                }));
                panicked |= ok.is_err();
                continue;
            }
            let start = Instant::now();
            while slot.state.load(Ordering::Acquire) != DONE {
                if start.elapsed() < self.spin {
                    std::hint::spin_loop();
                } else {
                    std::thread::yield_now();
                }
            }
            panicked |= slot.panicked.swap(false, Ordering::Relaxed);
            slot.state.store(IDLE, Ordering::Relaxed);
        }
        self.busy.store(false, Ordering::Release);
        if let Err(payload) = own {
            std::panic::resume_unwind(payload);
        }
        if panicked {
            panic!("a legible helper thread panicked running its share of a batch");
        }
    }
}

fn helper(slot: &Slot, spin: Duration) {
    loop {
        let mut idle_since = Instant::now();
        let mut spins = 0u32;
        while slot.state.load(Ordering::Acquire) != READY {
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(64) && idle_since.elapsed() >= spin {
                slot.parked.store(true, Ordering::SeqCst);
                // Re-check after announcing: a job stored before the flag
                // was visible would otherwise wait for nobody.
                if slot.state.load(Ordering::SeqCst) != READY {
                    std::thread::park_timeout(Duration::from_millis(100));
                }
                slot.parked.store(false, Ordering::SeqCst);
                idle_since = Instant::now();
            } else {
                std::hint::spin_loop();
            }
        }
        // Claim it; the caller may have taken it back meanwhile.
        if slot
            .state
            .compare_exchange(READY, RUNNING, Ordering::Acquire, Ordering::Relaxed)
            .is_err()
        {
            continue;
        }
        // SAFETY: READY was stored (Release) after the job was written, and
        // our swap to RUNNING keeps the caller from taking it back.
        let job = unsafe { (*slot.job.get()).expect("a READY slot holds a job") };
        let ok = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            (job.lo..job.hi).for_each(job.f);
        }))
        .is_ok();
        if !ok {
            slot.panicked.store(true, Ordering::Relaxed);
        }
        slot.state.store(DONE, Ordering::Release);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[test]
    fn every_part_runs_once() {
        let pool = Pool::new(2);
        for parts in [1, 2, 3, 7, 64] {
            for threads in [1, 2, 3, 8] {
                let hits: Vec<AtomicUsize> = (0..parts).map(|_| AtomicUsize::new(0)).collect();
                pool.run(parts, threads, &|i| {
                    hits[i].fetch_add(1, Ordering::Relaxed);
                });
                assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1));
            }
        }
    }

    #[test]
    fn a_panicking_part_reaches_the_caller_and_the_pool_keeps_working() {
        let pool = Pool::new(1);
        for bad in [0, 9] {
            // Part 0 is the caller's share, part 9 a helper's.
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                pool.run(10, 2, &|i| assert_ne!(i, bad, "part {i}"));
            }));
            assert!(r.is_err(), "part {bad}'s panic reached the caller");
            let n = AtomicUsize::new(0);
            pool.run(10, 2, &|_| {
                n.fetch_add(1, Ordering::Relaxed);
            });
            assert_eq!(n.load(Ordering::Relaxed), 10);
        }
    }

    #[test]
    fn parked_helpers_wake_and_concurrent_callers_fall_back() {
        let pool = Arc::new(Pool::new(1));
        std::thread::sleep(Duration::from_millis(5)); // past the spin: parked
        let sum = Mutex::new(0);
        pool.run(10, 2, &|i| *sum.lock().unwrap() += i);
        assert_eq!(*sum.lock().unwrap(), 45);
        let callers: Vec<_> = (0..4)
            .map(|_| {
                let pool = Arc::clone(&pool);
                std::thread::spawn(move || {
                    let n = AtomicUsize::new(0);
                    for _ in 0..100 {
                        pool.run(5, 2, &|_| {
                            n.fetch_add(1, Ordering::Relaxed);
                        });
                    }
                    n.load(Ordering::Relaxed)
                })
            })
            .collect();
        for c in callers {
            assert_eq!(c.join().unwrap(), 500);
        }
    }
}
