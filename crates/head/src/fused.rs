//! The fused host kernel: the whole head in a few flat passes over
//! contiguous f32 host memory, f64 arithmetic, no candle ops.
//!
//! Probabilities are handled in linear space while they are safely normal
//! (every product `P(a|pi,s) P(pi)` that matters at least [`TINY`](super::host::TINY)), which
//! needs one `exp` per Q-value and one `ln` per `(row, action)`. Anything
//! smaller (large Q gaps over a small `tau`, a tiny belief) is recomputed
//! exactly in log space for that `(row, action)` only, so the result is the
//! log-space one everywhere.

use std::cell::RefCell;

use legible_core::engine::simd::{self, Simd, WithSimd};

use super::host::{linear_ok, prior_column, zeros_are_exact, HostInputs, LegibilityRows};
use super::math::{ln_pos, madd};
use super::probs::{fill_weights, observer_probs};
use super::rare::Rare;
use super::select::argmax_lowest;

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
    /// `(row, action)` entries that linear space got wrong.
    rare: Vec<(usize, usize)>,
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
pub(crate) fn run(inp: &HostInputs<'_>) -> LegibilityRows {
    let mut out = LegibilityRows::default();
    run_into(inp, &mut out);
    out
}

/// [`run`] into the caller's buffers (cleared and refilled; no allocation
/// once they, and this thread's scratch, have grown to the batch).
pub(crate) fn run_into(inp: &HostInputs<'_>, out: &mut LegibilityRows) {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut s) => dispatch(inp, &mut s, out),
        Err(_) => dispatch(inp, &mut Scratch::default(), out),
    })
}

/// Whether every value is finite, compiled at the engine's SIMD level.
pub(crate) fn all_finite(q: &[f32]) -> bool {
    struct AllFinite<'a>(&'a [f32]);
    impl WithSimd for AllFinite<'_> {
        type Output = bool;
        #[inline(always)]
        fn with_simd<S: Simd>(self, _: S) -> bool {
            all_finite_generic(self.0)
        }
    }
    simd::dispatch(AllFinite(q))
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

/// The kernel at the engine's SIMD level (`legible_core::engine::simd`,
/// so `LEGIBLE_SIMD` lowers it too), through the same [`simd::dispatch`]
/// as every engine kernel: flat loops of `exp` / `ln` vectorize at the
/// level's width, with fused multiply-adds where it has them
/// ([`Simd::HAS_FMA`]).
fn dispatch(inp: &HostInputs<'_>, s: &mut Scratch, out: &mut LegibilityRows) {
    struct Head<'a, 'b>(&'a HostInputs<'b>, &'a mut Scratch, &'a mut LegibilityRows);
    impl WithSimd for Head<'_, '_> {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: Simd>(self, _: S) {
            if S::HAS_FMA {
                by_actions::<true>(self.0, self.1, self.2)
            } else {
                by_actions::<false>(self.0, self.1, self.2)
            }
        }
    }
    simd::dispatch(Head(inp, s, out))
}

/// Two actions (CartPole, most classic-control tasks) get a build with the
/// action count known at compile time, so that the short per-row loops unroll.
#[inline(always)]
fn by_actions<const FMA: bool>(inp: &HostInputs<'_>, s: &mut Scratch, out: &mut LegibilityRows) {
    if inp.dims.2 == 2 {
        run_with::<FMA, 2>(inp, s, out)
    } else {
        run_with::<FMA, 0>(inp, s, out)
    }
}

/// `A_FIXED`: the action count if known at compile time, 0 otherwise.
#[inline(always)]
fn run_with<const FMA: bool, const A_FIXED: usize>(
    inp: &HostInputs<'_>,
    s: &mut Scratch,
    out: &mut LegibilityRows,
) {
    let (b, c, _) = inp.dims;
    let a = if A_FIXED == 0 { inp.dims.2 } else { A_FIXED };
    let n = b * c * a;
    let LegibilityRows {
        action_probs,
        posterior,
        q_leg,
        legible_action: legible,
        greedy_action: greedy,
    } = out;
    for (v, len) in [
        (&mut *action_probs, n),
        (&mut *posterior, n),
        (&mut *q_leg, b * a),
    ] {
        v.clear();
        v.resize(len, 0.0);
    }
    legible.clear();
    greedy.clear();
    if n == 0 {
        return;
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
    observer_probs::<FMA>(inp, a, &mut s.p[..n], &mut s.e, action_probs);
    let p = &s.p[..n];
    let weighted = fill_weights::<FMA>(inp.prior, b, c, &mut s.w);

    // The joint P(a | pi, s) P(pi) (each row on its own scale): p itself for
    // a uniform prior.
    let joint: &[f64] = if weighted {
        let jp = &mut s.jp[..n];
        for ((jrow, prow), wrow) in jp
            .chunks_exact_mut(c * a)
            .zip(p.chunks_exact(c * a))
            .zip(s.w.chunks_exact(c))
        {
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

    // Per row: 1 / sum over policies (inf where the sum is 0: fixed below),
    // the posterior columns, and P(pi_R | s, a) in linear space; the rare
    // entries where linear space underflows are listed and redone in log
    // space. (No closures in the hot loops: they would not inherit the
    // target features.)
    let zero_ok = zeros_are_exact(inp);
    s.rare.clear();
    let per_row = posterior
        .chunks_exact_mut(c * a)
        .zip(joint.chunks_exact(c * a))
        .zip(
            s.inv[..b * a]
                .chunks_exact_mut(a)
                .zip(s.lpost[..b * a].chunks_exact_mut(a)),
        )
        .zip(inp.pursued);
    for (row, (((post, jrow), (iv, l)), &r)) in per_row.enumerate() {
        iv.copy_from_slice(&jrow[..a]);
        for jk in jrow[a..].chunks_exact(a) {
            for (t, &x) in iv.iter_mut().zip(jk) {
                *t += x;
            }
        }
        for t in iv.iter_mut() {
            *t = 1.0 / *t;
        }
        for (pk, jk) in post.chunks_exact_mut(a).zip(jrow.chunks_exact(a)) {
            for ((o, &x), &v) in pk.iter_mut().zip(jk).zip(iv.iter()) {
                *o = (x * v) as f32;
            }
        }
        let jr = &jrow[r * a..(r + 1) * a];
        for (j, ((l, &v), &x)) in l.iter_mut().zip(iv.iter()).zip(jr).enumerate() {
            *l = x * v;
            if !linear_ok(v, x, zero_ok) {
                if zero_ok && v == f64::INFINITY {
                    // Every joint exactly zero (a greedy observer whose policies all
                    // take another action): the posterior is the prior, and
                    // P(a | pi_R, s) = 0.
                    let w = if weighted {
                        &s.w[row * c..(row + 1) * c]
                    } else {
                        &[][..]
                    };
                    prior_column(w, c, a, j, post);
                    *l = 0.0;
                } else {
                    s.rare.push((row, j));
                }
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
        ctx.fix(
            &s.rare,
            posterior,
            &mut s.lpost[..b * a],
            &mut s.side,
            &mut s.lp,
            &mut s.lj,
        );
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
    for (row, ((ql, lp), &r)) in q_leg
        .chunks_exact_mut(a)
        .zip(lpost.chunks_exact(a))
        .zip(inp.pursued)
        .enumerate()
    {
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
        let (g, l) = if A_FIXED == 2 {
            // The same rule, branch-free: the second wins only if strictly larger.
            let g = (qr[1] > qr[0]) as usize;
            let none = ql[0] == f32::NEG_INFINITY && ql[1] == f32::NEG_INFINITY;
            (g, if none { g } else { (ql[1] > ql[0]) as usize })
        } else {
            let g = argmax_lowest(qr).unwrap_or(0);
            (g, argmax_lowest(ql).unwrap_or(g))
        };
        greedy.push(g as u32);
        legible.push(l as u32);
    }
}

#[cfg(test)]
mod tests;
