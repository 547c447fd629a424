//! The fused host kernel: the whole head in a few flat passes over
//! contiguous f32 host memory, f64 arithmetic, no candle ops.
//!
//! Probabilities are handled in linear space while they are safely normal
//! (every product `P(a|pi,s) P(pi)` that matters at least [`TINY`]), which
//! needs one `exp` per Q-value and one `ln` per `(row, action)`. Anything
//! smaller (large Q gaps over a small `tau`, a tiny belief) is recomputed
//! exactly in log space for that `(row, action)` only, so the result is the
//! log-space one everywhere.

use std::cell::RefCell;

use super::math::{exp_neg, ln_pos, madd};
use super::observer::{eps_greedy_masses, ObserverModel};
use super::rare::Rare;
use super::select::argmax_lowest;

/// Linear-space values below this are recomputed in log space.
pub(crate) const TINY: f64 = 1e-250;

/// The prior as the kernel reads it (already validated).
#[derive(Clone, Copy)]
pub(crate) enum HostPrior<'a> {
    Uniform,
    /// `[B, C]` probabilities.
    Probs(&'a [f32]),
    /// `[B, C]` log-probabilities (`-inf` for zero).
    Log(&'a [f64]),
}

pub(crate) struct HostInputs<'a> {
    pub q_r: &'a [f32],
    pub q_h: &'a [f32],
    pub dims: (usize, usize, usize),
    pub pursued: &'a [usize],
    pub prior: HostPrior<'a>,
    pub model: ObserverModel,
    pub alpha: f64,
}

pub(crate) struct HostOutputs {
    pub action_probs: Vec<f32>,
    pub posterior: Vec<f32>,
    pub q_leg: Vec<f32>,
    pub legible: Vec<u32>,
    pub greedy: Vec<u32>,
}

/// Per-thread scratch, reused across calls so that the hot path allocates
/// only its outputs.
#[derive(Default)]
struct Scratch {
    /// `P(a | pi, s)` as f64, `[B, C, A]`.
    p: Vec<f64>,
    /// `exp` arguments and results, `[B, C]` (the two-action case).
    e: Vec<f64>,
    /// Prior weights, `[B, C]`, each row on any positive scale (not for a
    /// uniform prior).
    w: Vec<f64>,
    /// The joint `P(a | pi, s) P(pi)` for a non-uniform prior, `[B, C, A]`.
    jp: Vec<f64>,
    /// `1 / sum_pi P(a | pi, s) P(pi)`, `[B, A]`.
    inv: Vec<f64>,
    /// Ratios `P(pi_R | s, a)`, then their logs, `[B, A]`.
    lpost: Vec<f64>,
    /// `(row, action)` entries (as `row * A + action`) that linear space got wrong.
    rare: Vec<usize>,
    /// Log-space overrides of `lpost`: `(index, log P(pi_R | s, a))`.
    side: Vec<(usize, f64)>,
    /// Log-probabilities of one row for the log-space fallback, `[C, A]`.
    lp: Vec<f64>,
    /// Log joint of one column for the fallback, `[C]`.
    lj: Vec<f64>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// Runs the head. The caller has validated everything: slice lengths match
/// `dims`, Q-values finite, `pursued < C`, prior rows non-negative and
/// normalised, model and alpha valid.
pub(crate) fn run(inp: &HostInputs<'_>) -> HostOutputs {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut s) => dispatch(inp, &mut s),
        Err(_) => dispatch(inp, &mut Scratch::default()),
    })
}

/// Whether every value is finite, with the widest vectors the CPU has.
pub(crate) fn all_finite(q: &[f32]) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            return unsafe { all_finite_avx2(q) };
        }
    }
    all_finite_generic(q)
}

#[inline(always)]
fn all_finite_generic(q: &[f32]) -> bool {
    // Not `all`: no early exit, so that it vectorizes.
    let mut ok = true;
    for x in q {
        ok &= x.is_finite();
    }
    ok
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn all_finite_avx2(q: &[f32]) -> bool {
    all_finite_generic(q)
}

/// The same kernel compiled three ways: AVX-512 or AVX2 with FMA where the
/// CPU has them (flat loops of `exp`/`ln` vectorize 8 or 4 wide), the
/// baseline otherwise.
fn dispatch(inp: &HostInputs<'_>, s: &mut Scratch) -> HostOutputs {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("fma") {
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F and FMA, checked just above.
                return unsafe { run_avx512(inp, s) };
            }
            if std::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2 and FMA, checked just above.
                return unsafe { run_avx2(inp, s) };
            }
        }
    }
    by_actions::<false>(inp, s)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn run_avx512(inp: &HostInputs<'_>, s: &mut Scratch) -> HostOutputs {
    by_actions::<true>(inp, s)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_avx2(inp: &HostInputs<'_>, s: &mut Scratch) -> HostOutputs {
    by_actions::<true>(inp, s)
}

/// Two actions (CartPole, most classic-control tasks) get a build with the
/// action count known at compile time, so that the short per-row loops unroll.
#[inline(always)]
fn by_actions<const FMA: bool>(inp: &HostInputs<'_>, s: &mut Scratch) -> HostOutputs {
    if inp.dims.2 == 2 {
        run_with::<FMA, 2>(inp, s)
    } else {
        run_with::<FMA, 0>(inp, s)
    }
}

/// `A_FIXED`: the action count if known at compile time, 0 otherwise.
#[inline(always)]
fn run_with<const FMA: bool, const A_FIXED: usize>(inp: &HostInputs<'_>, s: &mut Scratch) -> HostOutputs {
    let (b, c, _) = inp.dims;
    let a = if A_FIXED == 0 { inp.dims.2 } else { A_FIXED };
    let n = b * c * a;
    let mut action_probs = vec![0f32; n];
    let mut posterior = vec![0f32; n];
    let mut q_leg = vec![0f32; b * a];
    let mut legible = Vec::with_capacity(b);
    let mut greedy = Vec::with_capacity(b);
    if n == 0 {
        return HostOutputs {
            action_probs,
            posterior,
            q_leg,
            legible,
            greedy,
        };
    }

    // Scratch buffers only grow; every element used is written before it is read.
    for v in [&mut s.p, &mut s.jp] {
        if v.len() < n {
            v.resize(n, 0.0);
        }
    }
    for v in [&mut s.inv, &mut s.lpost] {
        if v.len() < b * a {
            v.resize(b * a, 0.0);
        }
    }
    s.side.clear();
    observer_probs::<FMA>(inp, a, &mut s.p[..n], &mut s.e, &mut action_probs);
    let p = &s.p[..n];
    let weighted = fill_weights::<FMA>(inp.prior, b, c, &mut s.w);

    // The joint P(a | pi, s) P(pi) (each row on its own scale): p itself for
    // a uniform prior.
    let joint: &[f64] = if weighted {
        let jp = &mut s.jp[..n];
        for ((jrow, prow), wrow) in jp.chunks_exact_mut(c * a).zip(p.chunks_exact(c * a)).zip(s.w.chunks_exact(c)) {
            for ((jk, pk), &wk) in jrow.chunks_exact_mut(a).zip(prow.chunks_exact(a)).zip(wrow) {
                for (x, &y) in jk.iter_mut().zip(pk) {
                    *x = y * wk;
                }
            }
        }
        jp
    } else {
        p
    };

    // 1 / sum over policies, [B, A] (inf where the sum is 0: fixed below),
    // and the posterior columns.
    let inv = &mut s.inv[..b * a];
    for (t, jrow) in inv.chunks_exact_mut(a).zip(joint.chunks_exact(c * a)) {
        t.copy_from_slice(&jrow[..a]);
        for jk in jrow[a..].chunks_exact(a) {
            for (t, &x) in t.iter_mut().zip(jk) {
                *t += x;
            }
        }
    }
    for t in inv.iter_mut() {
        *t = 1.0 / *t;
    }
    // (No closures in the hot loops: they would not inherit the target features.)
    for ((post, jrow), iv) in posterior.chunks_exact_mut(c * a).zip(joint.chunks_exact(c * a)).zip(inv.chunks_exact(a)) {
        for (pk, jk) in post.chunks_exact_mut(a).zip(jrow.chunks_exact(a)) {
            for ((o, &x), &iv) in pk.iter_mut().zip(jk).zip(iv) {
                *o = (x * iv) as f32;
            }
        }
    }

    // P(pi_R | s, a) per (row, action), in linear space; then the rare
    // entries where that underflows are redone in log space.
    let lpost = &mut s.lpost[..b * a];
    let zero_ok = zeros_are_exact(inp);
    s.rare.clear();
    for (row, ((l, iv), &r)) in lpost.chunks_exact_mut(a).zip(inv.chunks_exact(a)).zip(inp.pursued).enumerate() {
        let jr = &joint[(row * c + r) * a..(row * c + r + 1) * a];
        for (j, ((l, &iv), &x)) in l.iter_mut().zip(iv).zip(jr).enumerate() {
            *l = x * iv;
            if !linear_ok(iv, x, zero_ok) {
                s.rare.push(row * a + j);
            }
        }
    }
    if !s.rare.is_empty() {
        let ctx = Rare {
            inp,
            p,
            w: if weighted { &s.w[..b * c] } else { &[] },
            inv: &s.inv[..b * a],
        };
        ctx.fix(&s.rare, &mut posterior, &mut s.lpost[..b * a], &mut s.side, &mut s.lp, &mut s.lj);
    }

    // One flat, vectorizable pass of logs (0 -> -inf: P(a | pi_R, s) is
    // exactly zero), then the log-space overrides.
    let lpost = &mut s.lpost[..b * a];
    for x in lpost.iter_mut() {
        *x = if *x == 0.0 {
            f64::NEG_INFINITY
        } else {
            ln_pos::<FMA>(*x)
        };
    }
    for &(i, l) in &s.side {
        lpost[i] = l;
    }

    // Q_leg and the two argmaxes.
    let alpha = inp.alpha;
    let lim = f32::MAX as f64;
    for (row, ((ql, lp), &r)) in q_leg.chunks_exact_mut(a).zip(lpost.chunks_exact(a)).zip(inp.pursued).enumerate() {
        let qr = &inp.q_r[(row * c + r) * a..(row * c + r + 1) * a];
        if alpha == 0.0 {
            ql.copy_from_slice(qr);
        } else {
            for ((o, &q), &l) in ql.iter_mut().zip(qr).zip(lp) {
                *o = if l == f64::NEG_INFINITY {
                    f32::NEG_INFINITY
                } else {
                    madd::<FMA>(alpha, l, q as f64).clamp(-lim, lim) as f32
                };
            }
        }
        let g = argmax_lowest(qr).unwrap_or(0);
        greedy.push(g as u32);
        legible.push(argmax_lowest(ql).unwrap_or(g) as u32);
    }

    HostOutputs {
        action_probs,
        posterior,
        q_leg,
        legible,
        greedy,
    }
}

/// Whether a zero joint `P(a | pi, s) P(pi)` is exactly zero rather than
/// an underflow: true for the `eps = 0` observers (whose masses are exact)
/// unless the prior is a belief (whose weights can underflow).
#[inline(always)]
pub(crate) fn zeros_are_exact(inp: &HostInputs<'_>) -> bool {
    inp.model.has_zeros() && !matches!(inp.prior, HostPrior::Log(_))
}

/// Whether linear space got `(row, action)` right: the column's total is
/// normal (`inv` finite and not huge) and pi_R's joint `x` normal or an
/// exact zero (its log is then `-inf`, which the log pass gives for 0).
#[inline(always)]
pub(crate) fn linear_ok(inv: f64, x: f64, zero_ok: bool) -> bool {
    inv <= 1.0 / TINY && (x >= TINY || (zero_ok && x == 0.0))
}

/// `P(a | pi, s)` for every row into `p` (f64) and `out` (f32).
#[inline(always)]
fn observer_probs<const FMA: bool>(inp: &HostInputs<'_>, a: usize, p: &mut [f64], e: &mut Vec<f64>, out: &mut [f32]) {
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
                let p0 = if q0 > q1 { hi1 } else if q0 == q1 { hi2 } else { lo };
                let p1 = if q1 > q0 { hi1 } else if q0 == q1 { hi2 } else { lo };
                p[2 * r] = p0;
                p[2 * r + 1] = p1;
                out[2 * r] = p0 as f32;
                out[2 * r + 1] = p1 as f32;
            }
        }
        ObserverModel::EpsilonGreedy { .. } | ObserverModel::Greedy => {
            let eps = inp.model.eps().unwrap_or(0.0);
            let (hi1, lo) = eps_greedy_masses(eps, 1, a);
            for ((q, pr), o) in inp.q_h.chunks_exact(a).zip(p.chunks_exact_mut(a)).zip(out.chunks_exact_mut(a)) {
                let m = max_f32(q);
                let mut k = 0usize;
                for &x in q {
                    k += (x == m) as usize;
                }
                let hi = if k == 1 { hi1 } else { eps_greedy_masses(eps, k, a).0 };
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
fn fill_weights<const FMA: bool>(prior: HostPrior<'_>, b: usize, c: usize, w: &mut Vec<f64>) -> bool {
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

