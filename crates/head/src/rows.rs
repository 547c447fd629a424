//! [`LegibilityHead::compute_rows`]: the head on host slices, into buffers
//! the caller owns and reuses (the batch-1 path of a policy step: no
//! tensors, no allocation once warm).

use super::fused;
use super::head::{check_finite_slice, check_pursued, LegibilityHead, PRIOR_TOLERANCE};
use super::host::{HostInputs, HostPrior, LegibilityRows};
use legible_core::{Error, Result};

impl LegibilityHead {
    /// The head on Q-values `q` `[B, C, A]` (`dims`, row-major host f32)
    /// for the pursued policies (one per row) under `prior`, written into
    /// `out` (cleared and refilled): the same values as
    /// [`Self::compute`] on the same Q-values, without tensors. Once `out`
    /// and this thread's scratch have grown to the batch's size, a call
    /// allocates nothing.
    ///
    /// Errors as [`Self::compute`] does: shapes that do not match, a
    /// non-finite Q-value, a pursued policy out of range, a prior row that
    /// is not a distribution over the `C` policies.
    pub fn compute_rows(
        &self,
        q: &[f32],
        dims: (usize, usize, usize),
        pursued: &[usize],
        prior: HostPrior<'_>,
        out: &mut LegibilityRows,
    ) -> Result<()> {
        let (b, c, a) = dims;
        if c == 0 || a == 0 || b.checked_mul(c).and_then(|n| n.checked_mul(a)) != Some(q.len()) {
            return Err(Error::argument(
                "q_r",
                format!(
                    "{} Q-values for shape {dims:?} (batch, policies, actions; at least one policy and action)",
                    q.len()
                ),
            ));
        }
        check_pursued(pursued, b, c)?;
        check_finite_slice(q, "q_r")?;
        check_prior(prior, b, c)?;
        fused::run_into(
            &HostInputs {
                q_r: q,
                q_h: q,
                dims,
                pursued,
                prior,
                model: self.observer(),
                alpha: self.alpha(),
            },
            out,
        );
        Ok(())
    }
}

/// A prior's rows `[B, C]`: probabilities finite, `>= 0`, summing to 1
/// within [`PRIOR_TOLERANCE`]; log-probabilities finite or `-inf`, their
/// exponentials summing to 1 (what [`Belief::problem`](crate::Belief::problem) checks).
fn check_prior(prior: HostPrior<'_>, b: usize, c: usize) -> Result<()> {
    let (what, len) = match prior {
        HostPrior::Uniform => return Ok(()),
        HostPrior::Probs(p) => ("prior", p.len()),
        HostPrior::Log(l) => ("belief", l.len()),
    };
    if len != b * c {
        return Err(Error::argument(
            what,
            format!("{len} values for [{b}, {c}] (batch, policies)"),
        ));
    }
    for row in 0..b {
        let sum = match prior {
            HostPrior::Uniform => 1.0,
            HostPrior::Probs(p) => {
                let r = &p[row * c..(row + 1) * c];
                if let Some(x) = r.iter().find(|x| !(x.is_finite() && **x >= 0.0)) {
                    return Err(Error::argument(
                        what,
                        format!("row {row}: probabilities must be finite and >= 0, got {x}"),
                    ));
                }
                r.iter().map(|&x| x as f64).sum::<f64>()
            }
            HostPrior::Log(l) => {
                let r = &l[row * c..(row + 1) * c];
                if let Some(x) = r.iter().find(|x| x.is_nan() || **x == f64::INFINITY) {
                    return Err(Error::argument(
                        what,
                        format!("row {row}: log-probabilities must be finite or -inf, got {x}"),
                    ));
                }
                r.iter().map(|x| x.exp()).sum::<f64>()
            }
        };
        if (sum - 1.0).abs() > PRIOR_TOLERANCE {
            return Err(Error::argument(
                what,
                format!("row {row}: probabilities sum to {sum}, not 1"),
            ));
        }
    }
    Ok(())
}
