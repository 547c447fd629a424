//! The candle-ops path: the same head as [`super::fused`], as a chain of
//! tensor ops on the inputs' device (f64 where the device supports it, f32
//! on Metal). Same conventions for zeros, ties and fallbacks.

use candle_core::{DType, Device, Result, Tensor};

use super::observer::ObserverModel;
use legible_core::logspace::log_sum_exp_centred;

pub(crate) struct OpsOutputs {
    pub action_probs: Tensor,
    pub posterior: Tensor,
    pub q_leg: Tensor,
    pub legible: Vec<u32>,
    pub greedy: Vec<u32>,
}

/// `log_prior`: `[B, C]` log-probabilities on the device (`None`: uniform).
/// Inputs are validated by the caller; `B >= 1`.
pub(crate) fn run(
    q_r: &Tensor,
    q_h: &Tensor,
    pursued: &[usize],
    log_prior: Option<&Tensor>,
    model: ObserverModel,
    alpha: f64,
) -> Result<OpsOutputs> {
    let dev = q_r.device();
    let dt = work_dtype(dev);
    let lowest = if dt == DType::F64 {
        f64::MIN
    } else {
        f32::MIN as f64
    };
    let (b, c, a) = q_r.dims3()?;

    // log P(a | pi, s), [B, C, A]
    let qh = q_h.to_dtype(dt)?.contiguous()?;
    let m = qh.max_keepdim(2)?;
    let lp = match model {
        ObserverModel::Boltzmann { tau } => {
            let z = qh.broadcast_sub(&m)?.affine(1.0 / tau, 0.0)?.maximum(lowest)?;
            z.broadcast_sub(&log_sum_exp_centred(&z, 2)?)?
        }
        ObserverModel::EpsilonGreedy { .. } | ObserverModel::Greedy => {
            let eps = model.eps().unwrap_or(0.0);
            let mask = qh.broadcast_eq(&m)?.to_dtype(dt)?;
            let k = mask.sum_keepdim(2)?;
            mask.broadcast_div(&k)?.affine(1.0 - eps, eps / a as f64)?.log()?
        }
    };
    let action_probs = lp.exp()?.to_dtype(DType::F32)?;

    // log prior [B, C, 1], normalised.
    let lw = match log_prior {
        Some(t) => t.to_dtype(dt)?.reshape((b, c, 1))?,
        None => Tensor::zeros((b, c, 1), dt, dev)?.affine(1.0, -(c as f64).ln())?,
    };
    let (lw_m, lw_l) = logsumexp_parts(&lw, 1, lowest)?;
    let lw = lw.broadcast_sub(&lw_m)?.broadcast_sub(&lw_l)?;

    // Posterior over C for each action; the prior where no policy can act.
    let lj = lp.broadcast_add(&lw)?;
    let (lj_m, lj_l) = logsumexp_parts(&lj, 1, lowest)?; // [B, 1, A] each
    let lse = (&lj_m + &lj_l)?;
    let informative = lse.ge(lowest)?.broadcast_as((b, c, a))?.contiguous()?;
    let log_post = informative.where_cond(
        &lj.broadcast_sub(&lj_m)?.broadcast_sub(&lj_l)?,
        &lw.broadcast_as((b, c, a))?.contiguous()?,
    )?;
    let posterior = log_post.exp()?.to_dtype(DType::F32)?;

    // Rows of pi_R.
    let idx: Vec<u32> = pursued.iter().map(|&p| p as u32).collect();
    let idx = Tensor::from_vec(idx, (b, 1, 1), dev)?
        .broadcast_as((b, 1, a))?
        .contiguous()?;
    let pick = |t: &Tensor| -> Result<Tensor> { t.contiguous()?.gather(&idx, 1)?.squeeze(1) };
    let q_sel = pick(&q_r.to_dtype(dt)?)?; // [B, A]
    let q_leg = if alpha == 0.0 {
        q_sel.to_dtype(DType::F32)?
    } else {
        let possible = pick(&lj)?.ge(lowest)?;
        let lim = f32::MAX as f64;
        let val = (&q_sel + pick(&log_post)?.affine(alpha, 0.0)?)?.clamp(-lim, lim)?;
        let neg_inf = Tensor::full(f32::NEG_INFINITY, (b, a), dev)?;
        possible.where_cond(&val.to_dtype(DType::F32)?, &neg_inf)?
    };

    let (greedy_t, _) = argmax_lowest(&q_sel.to_dtype(DType::F32)?, dev)?;
    let (legible_t, best) = argmax_lowest(&q_leg, dev)?;
    let any_finite = best.ge(f32::MIN as f64)?;
    let legible = any_finite.where_cond(&legible_t, &greedy_t)?;
    Ok(OpsOutputs {
        action_probs,
        posterior,
        q_leg,
        legible: legible.to_vec1::<u32>()?,
        greedy: greedy_t.to_vec1::<u32>()?,
    })
}

/// The dtype the path computes in: f64 where the device has it.
pub(crate) fn work_dtype(dev: &Device) -> DType {
    if dev.is_metal() {
        DType::F32
    } else {
        DType::F64
    }
}

/// `log sum exp` over `dim`, keeping it, as `(m, l)` with the sum `m + l`:
/// `m` the maximum (at least `lowest`, the dtype's most negative finite
/// value) and `l` [`log_sum_exp_centred`](legible_core::logspace::log_sum_exp_centred) of `x - m`; `x - m - l` keeps a
/// log-probability near 0 that `x - (m + l)` would round away. `m + l` is
/// `-inf` where every entry is `-inf`.
fn logsumexp_parts(x: &Tensor, dim: usize, lowest: f64) -> Result<(Tensor, Tensor)> {
    let m = x.max_keepdim(dim)?.maximum(lowest)?;
    let l = log_sum_exp_centred(&x.broadcast_sub(&m)?, dim)?;
    Ok((m, l))
}

/// Per row of a `[B, A]` f32 tensor: the lowest index of the maximum, and
/// the maximum (both `[B]`).
fn argmax_lowest(t: &Tensor, dev: &Device) -> Result<(Tensor, Tensor)> {
    let (b, a) = t.dims2()?;
    let mx = t.max_keepdim(1)?;
    let hit = t.broadcast_eq(&mx)?;
    let ar = Tensor::arange(0u32, a as u32, dev)?
        .reshape((1, a))?
        .broadcast_as((b, a))?
        .contiguous()?;
    let past = Tensor::full(a as u32, (b, a), dev)?;
    let idx = hit.where_cond(&ar, &past)?.min(1)?;
    Ok((idx, mx.squeeze(1)?))
}
