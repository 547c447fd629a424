//! The fused kernel's first pass: the observer's `P(a | pi, s)` for every
//! row, and the prior as linear weights. Everything here is inlined into
//! the kernel's target-feature builds (`FMA` as there).

use super::host::{HostInputs, HostPrior};
use super::math::exp_neg;
use super::observer::{eps_greedy_masses, ObserverModel};

/// `P(a | pi, s)` for every row into `p` (f64) and `out` (f32).
#[inline(always)]
pub(crate) fn observer_probs<const FMA: bool>(
    inp: &HostInputs<'_>,
    a: usize,
    p: &mut [f64],
    e: &mut Vec<f64>,
    out: &mut [f32],
) {
    match inp.model {
        ObserverModel::Boltzmann { tau } if a == 2 => {
            // softmax of two: the larger gets 1 / (1 + e), the other e / (1 + e),
            // e = exp(-|q0 - q1| / tau): one exp per row.
            let inv_tau = 1.0 / tau;
            let rows = inp.q_h.len() / 2;
            let (q, p, out) = (&inp.q_h[..2 * rows], &mut p[..2 * rows], &mut out[..2 * rows]);
            if e.len() < rows {
                e.resize(rows, 0.0);
            }
            let e = &mut e[..rows];
            // Index loops over exact-length slices: these vectorize, zipped chunks don't.
            for r in 0..rows {
                e[r] = exp_neg::<FMA>(-((q[2 * r] as f64 - q[2 * r + 1] as f64) * inv_tau).abs());
            }
            for r in 0..rows {
                let hi = 1.0 / (1.0 + e[r]);
                let lo = e[r] * hi;
                let first = q[2 * r] >= q[2 * r + 1];
                let (p0, p1) = if first { (hi, lo) } else { (lo, hi) };
                p[2 * r] = p0;
                p[2 * r + 1] = p1;
                out[2 * r] = p0 as f32;
                out[2 * r + 1] = p1 as f32;
            }
        }
        ObserverModel::Boltzmann { tau } => {
            let inv_tau = 1.0 / tau;
            for (q, z) in inp.q_h.chunks_exact(a).zip(p.chunks_exact_mut(a)) {
                let m = max_f32(q) as f64;
                for (z, &x) in z.iter_mut().zip(q) {
                    *z = (x as f64 - m) * inv_tau;
                }
            }
            for z in p.iter_mut() {
                *z = exp_neg::<FMA>(*z);
            }
            for (e, o) in p.chunks_exact_mut(a).zip(out.chunks_exact_mut(a)) {
                // The argmax contributes exp(0) = 1, so sum >= 1.
                let mut sum = 0.0;
                for &x in e.iter() {
                    sum += x;
                }
                let inv = 1.0 / sum;
                for (e, o) in e.iter_mut().zip(o) {
                    *e *= inv;
                    *o = *e as f32;
                }
            }
        }
        ObserverModel::EpsilonGreedy { .. } | ObserverModel::Greedy if a == 2 => {
            let eps = inp.model.eps().unwrap_or(0.0);
            let (hi1, lo) = eps_greedy_masses(eps, 1, 2);
            let (hi2, _) = eps_greedy_masses(eps, 2, 2);
            let rows = inp.q_h.len() / 2;
            let (q, p, out) = (&inp.q_h[..2 * rows], &mut p[..2 * rows], &mut out[..2 * rows]);
            for r in 0..rows {
                let (q0, q1) = (q[2 * r], q[2 * r + 1]);
                let p0 = if q0 > q1 {
                    hi1
                } else if q0 == q1 {
                    hi2
                } else {
                    lo
                };
                let p1 = if q1 > q0 {
                    hi1
                } else if q0 == q1 {
                    hi2
                } else {
                    lo
                };
                p[2 * r] = p0;
                p[2 * r + 1] = p1;
                out[2 * r] = p0 as f32;
                out[2 * r + 1] = p1 as f32;
            }
        }
        ObserverModel::EpsilonGreedy { .. } | ObserverModel::Greedy => {
            let eps = inp.model.eps().unwrap_or(0.0);
            let (hi1, lo) = eps_greedy_masses(eps, 1, a);
            for ((q, pr), o) in inp
                .q_h
                .chunks_exact(a)
                .zip(p.chunks_exact_mut(a))
                .zip(out.chunks_exact_mut(a))
            {
                let m = max_f32(q);
                let mut k = 0usize;
                for &x in q {
                    k += (x == m) as usize;
                }
                let hi = if k == 1 {
                    hi1
                } else {
                    eps_greedy_masses(eps, k, a).0
                };
                for ((pr, o), &x) in pr.iter_mut().zip(o).zip(q) {
                    *pr = if x == m { hi } else { lo };
                    *o = *pr as f32;
                }
            }
        }
    }
}

#[inline(always)]
fn max_f32(q: &[f32]) -> f32 {
    let mut m = f32::NEG_INFINITY;
    for &x in q {
        m = if x > m { x } else { m };
    }
    m
}

/// The prior weights `[B, C]` into `w` (each row on any positive scale);
/// `false` for a uniform prior, which needs none.
#[inline(always)]
pub(crate) fn fill_weights<const FMA: bool>(
    prior: HostPrior<'_>,
    b: usize,
    c: usize,
    w: &mut Vec<f64>,
) -> bool {
    w.clear();
    match prior {
        HostPrior::Uniform => return false,
        HostPrior::Probs(p) => w.extend(p.iter().map(|&x| x as f64)),
        HostPrior::Log(l) => {
            for row in l.chunks_exact(c).take(b) {
                let mut m = f64::NEG_INFINITY;
                for &x in row {
                    m = if x > m { x } else { m };
                }
                // exp_neg maps -inf (a zero belief) to 0.
                for &x in row {
                    w.push(exp_neg::<FMA>(x - m));
                }
            }
        }
    }
    true
}
