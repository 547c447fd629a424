//! What the fused kernel ([`super::fused`]) and its two helpers (the
//! observer's probabilities, [`super::probs`], and the log-space recompute
//! of rare cells, [`super::rare`]) share: the kernel's inputs and outputs,
//! the linear-space threshold and the prior's column.

use super::observer::ObserverModel;

/// Linear-space values below this are recomputed in log space.
pub(crate) const TINY: f64 = 1e-250;

/// The observer's prior as host rows, for [`LegibilityHead::compute_rows`](crate::LegibilityHead::compute_rows)
/// (which checks it) and the fused kernel (which reads it checked).
#[derive(Debug, Clone, Copy)]
pub enum HostPrior<'a> {
    /// `1 / C` for every policy.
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

/// The head's outputs for `B` rows on the host, in buffers the caller
/// owns and [`LegibilityHead::compute_rows`](crate::LegibilityHead::compute_rows)
/// reuses: once they have grown to a batch's size, a call of that size or
/// less allocates nothing. The same values as [`LegibilityOutput`](crate::LegibilityOutput).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LegibilityRows {
    /// `P^H(a | pi, s)`, `[B, C, A]` row-major.
    pub action_probs: Vec<f32>,
    /// `P^H(pi | s, a)`, `[B, C, A]` row-major.
    pub posterior: Vec<f32>,
    /// `Q_leg`, `[B, A]`.
    pub q_leg: Vec<f32>,
    /// `argmax_a Q_leg` per row, `[B]`.
    pub legible_action: Vec<u32>,
    /// `argmax_a Q_R(pi_R)` per row, `[B]`.
    pub greedy_action: Vec<u32>,
}

/// Writes the prior (`w` normalised, uniform if empty) into column `j` of
/// one row `[C, A]` of the posterior.
pub(crate) fn prior_column(w: &[f64], c: usize, a: usize, j: usize, post_row: &mut [f32]) {
    if w.is_empty() {
        for k in 0..c {
            post_row[k * a + j] = 1.0 / c as f32;
        }
    } else {
        let mut sum_w = 0.0;
        for &x in w {
            sum_w += x;
        }
        for (k, &wk) in w.iter().enumerate() {
            post_row[k * a + j] = (wk / sum_w) as f32;
        }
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
