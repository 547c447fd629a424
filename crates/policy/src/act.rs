//! [`PolicySet::act_rows`]: a policy step on a few host rows, Q-values and
//! the legibility head in one call, into buffers the caller owns
//! ([`ActRows`]). A stacked set on the CPU runs its layers on this
//! thread's scratch and the head reads the Q-values where they landed:
//! once warm, no allocation, no tensor, no copy between the stages, and no
//! lock (the scratch is per thread, so callers on several threads run
//! side by side). Other forms compute their Q-values as
//! [`PolicySet::q_values`] does and copy them into the buffers.

use std::cell::RefCell;

use candle_core::DType;

use super::set::{PolicySet, SetForm, States};
use crate::error::{Error, Result};
use legible_core::engine::host;
use legible_head::{HostPrior, LegibilityHead, LegibilityRows};

/// What [`PolicySet::act_rows`] writes: the Q-values and the head's outputs
/// of `B` rows, on the host. Keep one per caller (per thread, per
/// episode) and hand it to every call: its buffers are reused.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActRows {
    /// `(B, C, A)` of the last call.
    pub dims: (usize, usize, usize),
    /// Q-values `[B, C, A]`, row-major.
    pub q_values: Vec<f32>,
    /// The head on them: action probabilities, posterior, `Q_leg`, the
    /// legible and greedy actions.
    pub head: LegibilityRows,
}

/// The observer's prior an [`PolicySet::act_rows`] call uses.
#[derive(Debug, Clone, Copy, Default)]
pub enum RowPrior<'a> {
    /// The set file's prior (uniform when it has none).
    #[default]
    Set,
    /// Beliefs as log-probabilities `[B, C]` (a
    /// [`Belief`](legible_head::Belief)'s `log_p` for each row, `-inf` for
    /// zero): a sequential observer's step.
    Log(&'a [f64]),
}

thread_local! {
    /// The set file's prior as f32 rows `[B, C]`, per thread.
    static PRIOR: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

impl PolicySet {
    /// One policy step for states `[B, ..state]`: the Q-values of every
    /// policy and `head` on them for the pursued policies (one per row)
    /// under `prior`, written into `out`. The same values as
    /// [`Self::q_values`] then [`Self::legibility`] (with the set's
    /// prior, or [`legible_head::Prior::Beliefs`] for [`RowPrior::Log`]).
    ///
    /// Host f32 states of a stacked set on the CPU take the batch-1 path:
    /// the layers and the head on this thread, in this thread's scratch
    /// and `out`; a warm call allocates nothing. Every other set, and
    /// tensor states, compute the Q-values as [`Self::q_values`] does and
    /// copy them into `out` first.
    ///
    /// Errors as those two calls do.
    pub fn act_rows<'a>(
        &self,
        states: impl Into<States<'a>>,
        pursued: &[usize],
        prior: RowPrior<'_>,
        head: &LegibilityHead,
        out: &mut ActRows,
    ) -> Result<()> {
        let states = states.into();
        let (c, a) = (self.n_policies(), self.n_actions());
        let mut fast = false;
        if let (States::F32(x, dims), SetForm::Stacked { stacked, .. }) = (states, &self.form) {
            self.check_host(DType::F32, x.len(), dims)?;
            self.settings.checks.check_f32(x)?;
            fast = stacked.forward_host_into(x, dims[0], &self.device, &mut out.q_values);
        }
        if !fast {
            let q = self.q_values(states)?;
            let ctx = |e| Error::tensor("Q-values to the host", e);
            let q = q.to_device(&candle_core::Device::Cpu).map_err(ctx)?;
            out.q_values.clear();
            match host::with_f32(&q, |v| out.q_values.extend_from_slice(v)) {
                Some(()) => {}
                None => out.q_values = host::to_f32_vec(&q).map_err(ctx)?,
            }
        }
        let b = out.q_values.len() / (c * a);
        out.dims = (b, c, a);
        let q = &out.q_values;
        let head_out = &mut out.head;
        match (prior, &self.settings.prior) {
            (RowPrior::Log(l), _) => head.compute_rows(q, out.dims, pursued, HostPrior::Log(l), head_out)?,
            (RowPrior::Set, None) => head.compute_rows(q, out.dims, pursued, HostPrior::Uniform, head_out)?,
            (RowPrior::Set, Some(p)) => PRIOR.with(|cell| -> Result<()> {
                let mut own = Vec::new();
                let mut guard = cell.try_borrow_mut();
                let rows = match guard.as_mut() {
                    Ok(v) => &mut **v,
                    Err(_) => &mut own,
                };
                rows.clear();
                for _ in 0..b {
                    rows.extend(p.iter().map(|&x| x as f32));
                }
                Ok(head.compute_rows(q, out.dims, pursued, HostPrior::Probs(rows), head_out)?)
            })?,
        }
        Ok(())
    }
}
