//! [`LegibilityHead`]: validation, then the fused host kernel or the
//! candle-ops path.

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use super::fused;
use super::host::{HostInputs, HostPrior};
use super::observer::ObserverModel;
use super::{ops, LegibilityInputs, LegibilityOutput, Prior, Pursued};
use legible_core::engine::host::{to_f32_vec, with_f32};
use legible_core::{Error, Result};

/// How far a prior row's sum may be from 1.
pub const PRIOR_TOLERANCE: f64 = 1e-4;

/// The observer model `g` and the regularisation strength `alpha`: maps the
/// Q-values of a policy set to legible actions (see the [module docs](super)).
///
/// Deserializes from `{"observer": {"kind": "boltzmann", "tau": 0.1}, "alpha": 1.0}`
/// and validates while doing so.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "HeadConfig")]
pub struct LegibilityHead {
    observer: ObserverModel,
    alpha: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct HeadConfig {
    observer: ObserverModel,
    alpha: f64,
}

impl TryFrom<HeadConfig> for LegibilityHead {
    type Error = Error;
    fn try_from(c: HeadConfig) -> Result<Self> {
        LegibilityHead::new(c.observer, c.alpha)
    }
}

/// What validation hands to the two paths.
struct Checked<'a> {
    dims: (usize, usize, usize),
    q_h: &'a Tensor,
    pursued: Vec<usize>,
}

impl LegibilityHead {
    /// `alpha` must be finite and `>= 0`; the observer's parameters valid.
    pub fn new(observer: ObserverModel, alpha: f64) -> Result<Self> {
        observer.validate()?;
        if !(alpha.is_finite() && alpha >= 0.0) {
            return Err(Error::argument(
                "alpha",
                format!("the regularisation strength must be finite and >= 0, got {alpha}"),
            ));
        }
        Ok(LegibilityHead { observer, alpha })
    }

    /// The observer's action model `g` (validated).
    pub fn observer(&self) -> ObserverModel {
        self.observer
    }

    /// The regularisation strength `alpha` (finite, `>= 0`; 0 makes the
    /// legible action the greedy one).
    pub fn alpha(&self) -> f64 {
        self.alpha
    }

    /// Runs the head: the fused host kernel when `Q_R` and `Q_H` are
    /// contiguous f32 CPU tensors, the candle-ops path otherwise.
    pub fn compute(&self, inp: &LegibilityInputs<'_>) -> Result<LegibilityOutput> {
        let chk = self.check(inp)?;
        let same = inp.q_h.is_none_or(|q| q.id() == inp.q_r.id());
        let fast = with_f32(inp.q_r, |q_r| {
            if same {
                Some(self.run_host(inp, &chk, q_r, q_r))
            } else {
                with_f32(chk.q_h, |q_h| self.run_host(inp, &chk, q_r, q_h))
            }
        });
        match fast.flatten() {
            Some(out) => out,
            None => self.run_ops(inp, chk),
        }
    }

    /// Runs the candle-ops path whatever the device (the path non-CPU
    /// tensors take); same results as [`Self::compute`].
    pub fn compute_ops(&self, inp: &LegibilityInputs<'_>) -> Result<LegibilityOutput> {
        let chk = self.check(inp)?;
        self.run_ops(inp, chk)
    }

    fn run_host(
        &self,
        inp: &LegibilityInputs<'_>,
        chk: &Checked<'_>,
        q_r: &[f32],
        q_h: &[f32],
    ) -> Result<LegibilityOutput> {
        check_finite_slice(q_r, "q_r")?;
        if !std::ptr::eq(q_r, q_h) {
            check_finite_slice(q_h, "q_h")?;
        }
        let (b, c, a) = chk.dims;
        let probs;
        let logs;
        let prior = match inp.prior {
            Prior::Uniform => HostPrior::Uniform,
            Prior::Probs(t) => {
                probs = prior_values(t, b, c)?;
                HostPrior::Probs(&probs)
            }
            Prior::Beliefs(bs) => {
                logs = belief_values(bs, b, c)?;
                HostPrior::Log(&logs)
            }
        };
        let out = fused::run(&HostInputs {
            q_r,
            q_h,
            dims: chk.dims,
            pursued: &chk.pursued,
            prior,
            model: self.observer,
            alpha: self.alpha,
        });
        let dev = Device::Cpu;
        let t = |v: Vec<f32>, shape: &[usize], what: &str| {
            Tensor::from_vec(v, shape, &dev).map_err(|e| Error::tensor(what, e))
        };
        Ok(LegibilityOutput {
            action_probs: t(out.action_probs, &[b, c, a], "action_probs")?,
            posterior: t(out.posterior, &[b, c, a], "posterior")?,
            q_leg: t(out.q_leg, &[b, a], "q_leg")?,
            legible_action: out.legible_action,
            greedy_action: out.greedy_action,
            pursued: chk.pursued.clone(),
        })
    }

    fn run_ops(&self, inp: &LegibilityInputs<'_>, chk: Checked<'_>) -> Result<LegibilityOutput> {
        let (b, c, a) = chk.dims;
        let dev = inp.q_r.device();
        let ctx = |e| Error::tensor("legibility head (candle ops)", e);
        check_finite_tensor(inp.q_r, "q_r")?;
        if inp.q_h.is_some() {
            check_finite_tensor(chk.q_h, "q_h")?;
        }
        let log_prior = match inp.prior {
            Prior::Uniform => None,
            Prior::Probs(t) => {
                prior_values(t, b, c)?;
                Some(
                    t.to_device(dev)
                        .and_then(|t| t.to_dtype(ops::work_dtype(dev))?.log())
                        .map_err(ctx)?,
                )
            }
            Prior::Beliefs(bs) => {
                let l = belief_values(bs, b, c)?;
                Some(
                    Tensor::from_vec(l, (b, c), &Device::Cpu)
                        .and_then(|t| t.to_device(dev))
                        .map_err(ctx)?,
                )
            }
        };
        if b == 0 {
            let z = |shape: &[usize]| Tensor::zeros(shape, DType::F32, dev).map_err(ctx);
            return Ok(LegibilityOutput {
                action_probs: z(&[0, c, a])?,
                posterior: z(&[0, c, a])?,
                q_leg: z(&[0, a])?,
                legible_action: vec![],
                greedy_action: vec![],
                pursued: vec![],
            });
        }
        let out = ops::run(
            inp.q_r,
            chk.q_h,
            &chk.pursued,
            log_prior.as_ref(),
            self.observer,
            self.alpha,
        )
        .map_err(ctx)?;
        Ok(LegibilityOutput {
            action_probs: out.action_probs,
            posterior: out.posterior,
            q_leg: out.q_leg,
            legible_action: out.legible,
            greedy_action: out.greedy,
            pursued: chk.pursued,
        })
    }

    /// Shapes, devices, dtypes and `pi_R`; the values of Q and of the prior
    /// are checked by the path that reads them.
    fn check<'a>(&self, inp: &LegibilityInputs<'a>) -> Result<Checked<'a>> {
        let q_r = inp.q_r;
        let dims = q_dims(q_r, "q_r")?;
        let q_h = inp.q_h.unwrap_or(q_r);
        if let Some(q) = inp.q_h {
            let dh = q_dims(q, "q_h")?;
            if dh != dims {
                return Err(Error::argument(
                    "q_h",
                    format!("the observer's Q-values have shape {:?}, q_r has {:?}", dh, dims),
                ));
            }
            if !q.device().same_device(q_r.device()) {
                return Err(Error::argument("q_h", "on a different device from q_r"));
            }
        }
        let pursued = pursued_indices(inp.pursued, dims.0, dims.1)?;
        Ok(Checked { dims, q_h, pursued })
    }
}

fn q_dims(t: &Tensor, name: &str) -> Result<(usize, usize, usize)> {
    let (b, c, a) = t.dims3().map_err(|_| {
        Error::argument(
            name,
            format!(
                "expected a [B, C, A] tensor (batch, policies, actions), got shape {:?}",
                t.dims()
            ),
        )
    })?;
    if c == 0 || a == 0 {
        return Err(Error::argument(
            name,
            format!(
                "needs at least one policy and one action, got shape {:?}",
                t.dims()
            ),
        ));
    }
    if !t.dtype().is_float() {
        return Err(Error::argument(
            name,
            format!("expected a float tensor, got {:?}", t.dtype()),
        ));
    }
    Ok((b, c, a))
}

pub(crate) fn check_finite_slice(q: &[f32], name: &str) -> Result<()> {
    if fused::all_finite(q) {
        return Ok(());
    }
    let (i, x) = q
        .iter()
        .enumerate()
        .find(|(_, x)| !x.is_finite())
        .unwrap_or((0, &f32::NAN));
    Err(Error::argument(
        name,
        format!("Q-values must be finite, element {i} is {x}"),
    ))
}

fn check_finite_tensor(t: &Tensor, name: &str) -> Result<()> {
    // x - x is 0 for finite x and NaN otherwise, so the sum is NaN iff any is.
    let s = t
        .sub(t)
        .and_then(|d| d.sum_all()?.to_dtype(DType::F32)?.to_scalar::<f32>())
        .map_err(|e| Error::tensor(format!("checking {name}"), e))?;
    if s.is_nan() {
        return Err(Error::argument(
            name,
            "Q-values must be finite (found NaN or inf)",
        ));
    }
    Ok(())
}

/// `ix` names one pursued policy per row (`b` of them), each below `c`.
pub(crate) fn check_pursued(ix: &[usize], b: usize, c: usize) -> Result<()> {
    if ix.len() != b {
        return Err(Error::argument(
            "pi_r",
            format!("expected one pursued policy per row ({b}), got {}", ix.len()),
        ));
    }
    if let Some((row, i)) = ix.iter().enumerate().find(|(_, &i)| i >= c) {
        return Err(Error::argument(
            "pi_r",
            format!("row {row}: policy {i} out of range for {c} policies"),
        ));
    }
    Ok(())
}

fn pursued_indices(p: Pursued<'_>, b: usize, c: usize) -> Result<Vec<usize>> {
    let v: Vec<i64> = match p {
        Pursued::Indices(ix) => {
            check_pursued(ix, b, c)?;
            return Ok(ix.to_vec());
        }
        Pursued::Tensor(t) => {
            if t.rank() != 1 {
                return Err(Error::argument(
                    "pi_r",
                    format!("expected a [B] tensor, got shape {:?}", t.dims()),
                ));
            }
            match t.dtype() {
                DType::U8 | DType::U32 | DType::I16 | DType::I32 | DType::I64 => {}
                other => {
                    return Err(Error::argument(
                        "pi_r",
                        format!("expected an integer tensor, got {other:?}"),
                    ))
                }
            }
            t.to_dtype(DType::I64)
                .and_then(|t| t.to_vec1::<i64>())
                .map_err(|e| Error::tensor("pi_r", e))?
        }
    };
    if v.len() != b {
        return Err(Error::argument(
            "pi_r",
            format!("expected one pursued policy per row ({b}), got {}", v.len()),
        ));
    }
    v.iter()
        .enumerate()
        .map(|(row, &i)| {
            if i < 0 || i as u64 >= c as u64 {
                Err(Error::argument(
                    "pi_r",
                    format!("row {row}: policy {i} out of range for {c} policies"),
                ))
            } else {
                Ok(i as usize)
            }
        })
        .collect()
}

/// The prior's values on the host, checked: shape `[B, C]`, finite,
/// non-negative, rows summing to 1 within [`PRIOR_TOLERANCE`].
fn prior_values(t: &Tensor, b: usize, c: usize) -> Result<Vec<f32>> {
    if t.dims() != [b, c] {
        return Err(Error::argument(
            "prior",
            format!("expected shape [{b}, {c}] (batch, policies), got {:?}", t.dims()),
        ));
    }
    let v = with_f32(t, |s| s.to_vec())
        .map(Ok)
        .unwrap_or_else(|| to_f32_vec(t))
        .map_err(|e| Error::tensor("prior", e))?;
    for (row, r) in v.chunks_exact(c).enumerate() {
        if let Some(x) = r.iter().find(|x| !(x.is_finite() && **x >= 0.0)) {
            return Err(Error::argument(
                "prior",
                format!("row {row}: probabilities must be finite and >= 0, got {x}"),
            ));
        }
        let sum: f64 = r.iter().map(|&x| x as f64).sum();
        if (sum - 1.0).abs() > PRIOR_TOLERANCE {
            return Err(Error::argument(
                "prior",
                format!("row {row}: probabilities sum to {sum}, not 1"),
            ));
        }
    }
    Ok(v)
}

/// The beliefs as a flat `[B, C]` log-prior, checked.
fn belief_values(bs: &[super::Belief], b: usize, c: usize) -> Result<Vec<f64>> {
    if bs.len() != b {
        return Err(Error::argument(
            "belief",
            format!("expected one belief per row ({b}), got {}", bs.len()),
        ));
    }
    let mut out = Vec::with_capacity(b * c);
    for (row, belief) in bs.iter().enumerate() {
        if let Some(why) = belief.problem(c) {
            return Err(Error::argument("belief", format!("row {row}: {why}")));
        }
        out.extend_from_slice(&belief.log_p);
    }
    Ok(out)
}
