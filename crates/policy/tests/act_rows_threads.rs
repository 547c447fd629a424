//! One set shared by several threads, each calling `PolicySet::act_rows`
//! with its own buffers (the set's scratch is per thread): 8,000 calls
//! from 4 threads answer bit for bit what the same calls give one after
//! another, and what `q_values` then `legibility` give; the other forms
//! (here Q-tables) take the fallback with the same values.

use std::sync::Arc;

use candle_core::Device;
use legible_policy::{ActRows, PolicySet, RowPrior, States};

const THREADS: usize = 4;
const CALLS: usize = 2000;

/// Call `i`'s state row, pursued policy and (odd calls) a belief.
fn call(set: &PolicySet, all: &[f32], i: usize, out: &mut ActRows) {
    let n = all.len() / 4;
    let x = &all[(i % n) * 4..(i % n + 1) * 4];
    let head = set.head(None).unwrap();
    let belief = [0.4f64, 0.3, 0.2, 0.1].map(f64::ln);
    let prior = if i % 2 == 1 {
        RowPrior::Log(&belief)
    } else {
        RowPrior::Set
    };
    set.act_rows(States::F32(x, &[1, 4]), &[i % 4], prior, &head, out)
        .unwrap();
}

#[test]
fn concurrent_act_rows_calls_match_serial_ones() {
    let dir = legible_testing::models().join("cartpole-targets");
    let set = Arc::new(PolicySet::load(&dir.join("set.toml"), &Device::Cpu).unwrap());
    let states = legible_testing::npy(&dir.join("states.npy"));
    let all: Arc<Vec<f32>> = Arc::new(states.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    let serial: Vec<ActRows> = (0..THREADS * CALLS)
        .map(|i| {
            let mut out = ActRows::default();
            call(&set, &all, i, &mut out);
            out
        })
        .collect();
    let handles: Vec<_> = (0..THREADS)
        .map(|t| {
            let (set, all) = (set.clone(), all.clone());
            std::thread::spawn(move || {
                // One buffer per thread, reused: what a caller keeps.
                let mut out = ActRows::default();
                (0..CALLS)
                    .map(|k| {
                        let i = k * THREADS + t;
                        call(&set, &all, i, &mut out);
                        (i, out.clone())
                    })
                    .collect::<Vec<_>>()
            })
        })
        .collect();
    let mut mismatches = 0;
    let mut seen = 0;
    for h in handles {
        for (i, got) in h.join().unwrap() {
            seen += 1;
            mismatches += usize::from(got != serial[i]);
        }
    }
    assert_eq!(seen, THREADS * CALLS);
    assert_eq!(
        mismatches, 0,
        "{mismatches} of {seen} concurrent calls differ from serial ones"
    );

    // The serial calls are the tensor path's values.
    let head = set.head(None).unwrap();
    let n = all.len() / 4;
    for (i, got) in serial.iter().enumerate().step_by(2).take(64) {
        let x = &all[(i % n) * 4..(i % n + 1) * 4];
        let q = set.q_values(States::F32(x, &[1, 4])).unwrap();
        assert_eq!(got.q_values, q.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        let want = set.legibility(&q, &[i % 4], &head).unwrap();
        assert_eq!(got.head.legible_action, want.legible_action);
        assert_eq!(got.head.greedy_action, want.greedy_action);
        let post = want.posterior.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(got.head.posterior, post);
    }
}

#[test]
fn other_forms_fall_back_with_the_same_values() {
    let dir = legible_testing::models().join("gridworld");
    let set = PolicySet::load(&dir.join("set.toml"), &Device::Cpu).unwrap();
    let head = set.head(None).unwrap();
    let idx: Vec<i64> = vec![0, 3, 7];
    let pursued = [0usize, 1, 2];
    let mut out = ActRows::default();
    set.act_rows(States::I64(&idx, &[3]), &pursued, RowPrior::Set, &head, &mut out)
        .unwrap();
    let q = set.q_values(States::I64(&idx, &[3])).unwrap();
    assert_eq!(out.q_values, q.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    let want = set.legibility(&q, &pursued, &head).unwrap();
    assert_eq!(out.head.legible_action, want.legible_action);
    assert_eq!(
        out.head.q_leg,
        want.q_leg.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    );
}
