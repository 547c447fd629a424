//! Every build of the fused kernel (baseline / FMA, any or two actions)
//! gives the same results; the integration tests check one of them (the
//! one this CPU dispatches to) against the reference.

use super::*;
use crate::host::HostPrior;
use crate::observer::ObserverModel;
use crate::reference::reference;

/// One build of the kernel on fresh scratch and buffers.
fn rows<const FMA: bool, const A_FIXED: usize>(inp: &HostInputs<'_>) -> LegibilityRows {
    let mut out = LegibilityRows::default();
    run_with::<FMA, A_FIXED>(inp, &mut Scratch::default(), &mut out);
    out
}

fn lcg(seed: &mut u64) -> f64 {
    *seed = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (*seed >> 11) as f64 / (1u64 << 53) as f64
}

fn close(x: f32, y: f32) -> bool {
    x == y || (x - y).abs() as f64 <= 1e-6 * (y.abs() as f64).max(1.0)
}

fn same(a: &LegibilityRows, b: &LegibilityRows, what: &str) {
    for (name, x, y) in [
        ("action_probs", &a.action_probs, &b.action_probs),
        ("posterior", &a.posterior, &b.posterior),
        ("q_leg", &a.q_leg, &b.q_leg),
    ] {
        assert_eq!(x.len(), y.len());
        for (i, (&u, &v)) in x.iter().zip(y).enumerate() {
            assert!(close(u, v), "{what} {name}[{i}]: {u} vs {v}");
        }
    }
    assert_eq!(a.greedy_action, b.greedy_action, "{what} greedy");
    assert_eq!(a.legible_action, b.legible_action, "{what} legible");
}

#[test]
fn every_build_agrees() {
    let mut seed = 7u64;
    let models = [
        ObserverModel::Boltzmann { tau: 0.7 },
        ObserverModel::Boltzmann { tau: 0.01 }, // log-space fallbacks
        ObserverModel::EpsilonGreedy { eps: 0.3 },
        ObserverModel::Greedy,
    ];
    for (b, c, a) in [(7, 3, 2), (5, 4, 3), (3, 1, 2), (4, 5, 1), (6, 2, 2)] {
        for model in models {
            for prior_kind in 0..3 {
                // Half-steps make ties; a few huge values make underflows.
                let q: Vec<f32> = (0..b * c * a)
                    .map(|_| {
                        let u = lcg(&mut seed);
                        if u < 0.1 {
                            1e4
                        } else {
                            ((lcg(&mut seed) * 8.0).round() * 0.5 - 2.0) as f32
                        }
                    })
                    .collect();
                let pursued: Vec<usize> = (0..b).map(|_| (lcg(&mut seed) * c as f64) as usize % c).collect();
                let mut probs = vec![0f32; b * c];
                let mut logs = vec![0f64; b * c];
                for row in 0..b {
                    let w: Vec<f64> = (0..c)
                        .map(|k| if k == 0 { 0.0 } else { lcg(&mut seed) + 0.1 })
                        .collect();
                    let w = if c == 1 { vec![1.0] } else { w };
                    let sum: f64 = w.iter().sum();
                    for k in 0..c {
                        probs[row * c + k] = (w[k] / sum) as f32;
                        logs[row * c + k] = (w[k] / sum).ln();
                    }
                }
                let prior = match prior_kind {
                    0 => HostPrior::Uniform,
                    1 => HostPrior::Probs(&probs),
                    _ => HostPrior::Log(&logs),
                };
                let inp = HostInputs {
                    q_r: &q,
                    q_h: &q,
                    dims: (b, c, a),
                    pursued: &pursued,
                    prior,
                    model,
                    alpha: 1.5,
                };
                let what = format!("{model:?} dims {:?} prior {prior_kind}", (b, c, a));
                let base = rows::<false, 0>(&inp);
                same(&base, &rows::<true, 0>(&inp), &what);
                legible_core::engine::simd::for_each_level(|level| {
                    same(&base, &run(&inp), &format!("{what} at {level}"));
                });
                if a == 2 {
                    same(&base, &rows::<false, 2>(&inp), &what);
                    same(&base, &rows::<true, 2>(&inp), &what);
                }
                // Scratch reused across shapes gives the same results.
                same(&base, &run(&inp), &what);
                // And the baseline build is the reference's head.
                let qf: Vec<f64> = q.iter().map(|&x| x as f64).collect();
                let lp: Option<Vec<f64>> = match prior_kind {
                    0 => None,
                    1 => Some(probs.iter().map(|&x| (x as f64).ln()).collect()),
                    _ => Some(logs.clone()),
                };
                let rf = reference(&qf, &qf, (b, c, a), &pursued, lp.as_deref(), model, 1.5);
                for (got, want) in [
                    (&base.action_probs, &rf.action_probs),
                    (&base.posterior, &rf.posterior),
                    (&base.q_leg, &rf.q_leg),
                ] {
                    for (&g, &w) in got.iter().zip(want) {
                        let ok = if w == f64::NEG_INFINITY {
                            g == f32::NEG_INFINITY
                        } else {
                            (g as f64 - w).abs() <= 1e-5 * w.abs().max(1.0)
                        };
                        assert!(ok, "{what}: {g} vs reference {w}");
                    }
                }
            }
        }
    }
}

#[test]
fn finiteness_check() {
    let mut q = vec![1.0f32; 37];
    legible_core::engine::simd::for_each_level(|level| {
        assert!(all_finite(&q), "{level}");
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            q[29] = bad;
            assert!(!all_finite(&q) && !all_finite_generic(&q), "{level}");
            q[29] = 0.0;
        }
    });
}
