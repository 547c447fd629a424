//! The fused kernel's rare cases: `(row, action)` entries where linear
//! space underflows (huge Q gaps over a small `tau`, tiny beliefs) or a
//! probability is exactly zero. Each is redone exactly in log space.

use super::host::{prior_column, HostInputs, HostPrior, TINY};
use super::math::log_sum_exp_parts;

/// What the fix-up reads: the kernel's linear-space intermediates.
pub(crate) struct Rare<'a, 'b> {
    pub inp: &'a HostInputs<'b>,
    /// `P(a | pi, s)`, `[B, C, A]`.
    pub p: &'a [f64],
    /// Prior weights `[B, C]`; empty for a uniform prior.
    pub w: &'a [f64],
    /// `1 / sum_pi joint`, `[B, A]`.
    pub inv: &'a [f64],
}

impl Rare<'_, '_> {
    /// Rewrites the posterior column and `lpost` (the linear ratio, `0` for
    /// an exact zero, `1` plus a `side` entry with the log-space value) of
    /// each listed `(row, action)`.
    pub fn fix(
        &self,
        entries: &[(usize, usize)],
        posterior: &mut [f32],
        lpost: &mut [f64],
        side: &mut Vec<(usize, f64)>,
        lp: &mut Vec<f64>,
        lj: &mut Vec<f64>,
    ) {
        let inp = self.inp;
        let (_, c, a) = inp.dims;
        let has_zeros = inp.model.has_zeros();
        for &(row, j) in entries {
            let i = row * a + j;
            let post_row = &mut posterior[row * c * a..(row + 1) * c * a];
            let r = inp.pursued[row];
            let exact_zero_r =
                (has_zeros && self.p[(row * c + r) * a + j] == 0.0) || prior_is_zero(inp.prior, row, c, r);
            if self.inv[i] <= 1.0 / TINY {
                // The column is fine in linear space; only pi_R's entry is tiny.
                lpost[i] = if exact_zero_r {
                    0.0
                } else {
                    side.push((i, log_space_column(inp, row, j, None, lp, lj)));
                    1.0
                };
            } else if has_zeros && (0..c).all(|k| self.p[(row * c + k) * a + j] == 0.0) {
                // No policy could take this action: the posterior is the prior.
                self.prior_column(row, j, post_row);
                lpost[i] = 0.0;
            } else {
                let l = log_space_column(inp, row, j, Some(post_row), lp, lj);
                lpost[i] = if exact_zero_r {
                    0.0
                } else {
                    side.push((i, l));
                    1.0
                };
            }
        }
    }

    /// Writes the prior into column `j` of one row of the posterior.
    fn prior_column(&self, row: usize, j: usize, post_row: &mut [f32]) {
        let (_, c, a) = self.inp.dims;
        let w = if self.w.is_empty() {
            &[][..]
        } else {
            &self.w[row * c..(row + 1) * c]
        };
        prior_column(w, c, a, j, post_row);
    }
}

fn log_prior(prior: HostPrior<'_>, row: usize, c: usize, k: usize) -> f64 {
    match prior {
        HostPrior::Uniform => -(c as f64).ln(),
        HostPrior::Probs(p) => (p[row * c + k] as f64).ln(),
        HostPrior::Log(l) => l[row * c + k],
    }
}

fn prior_is_zero(prior: HostPrior<'_>, row: usize, c: usize, k: usize) -> bool {
    match prior {
        HostPrior::Uniform => false,
        HostPrior::Probs(p) => p[row * c + k] == 0.0,
        HostPrior::Log(l) => l[row * c + k] == f64::NEG_INFINITY,
    }
}

/// The log-space computation for one `(row, action j)`: returns
/// `log P(pi_R | s, a_j)` and, if `post_row` is given, writes the posterior
/// column `[., j]` into it. Used only where linear space underflows.
fn log_space_column(
    inp: &HostInputs<'_>,
    row: usize,
    j: usize,
    post_row: Option<&mut [f32]>,
    lp: &mut Vec<f64>,
    lj: &mut Vec<f64>,
) -> f64 {
    let (_, c, a) = inp.dims;
    lp.clear();
    lp.resize(c * a, 0.0);
    for k in 0..c {
        let q = &inp.q_h[(row * c + k) * a..(row * c + k + 1) * a];
        inp.model.log_probs_into(q, &mut lp[k * a..(k + 1) * a]);
    }
    lj.clear();
    lj.extend((0..c).map(|k| lp[k * a + j] + log_prior(inp.prior, row, c, k)));
    let (m, l) = log_sum_exp_parts(lj);
    let lse = m + l;
    let r = inp.pursued[row];
    if let Some(post) = post_row {
        if lse == f64::NEG_INFINITY {
            // No policy with non-zero prior takes a_j: the posterior is the prior.
            let lw: Vec<f64> = (0..c).map(|k| log_prior(inp.prior, row, c, k)).collect();
            let lse_w = logsumexp(&lw);
            for k in 0..c {
                post[k * a + j] = (lw[k] - lse_w).exp() as f32;
            }
        } else {
            for k in 0..c {
                post[k * a + j] = (lj[k] - lse).exp() as f32;
            }
        }
    }
    if lj[r] == f64::NEG_INFINITY {
        f64::NEG_INFINITY
    } else {
        (lj[r] - m) - l
    }
}

/// `log sum exp(x)`, `-inf` for an empty or all `-inf` input
/// ([`log_sum_exp_parts`] added up; subtract the parts one by one to keep a
/// tiny log-probability).
pub(crate) fn logsumexp(x: &[f64]) -> f64 {
    let (m, l) = log_sum_exp_parts(x);
    m + l
}
