//! Log-sum-exp that keeps a log-probability near 0: the one form the ONNX
//! ops (LogSoftmax, ReduceLogSumExp) and the legibility head (observer
//! log-probabilities, the sequential belief) compute log space with.
//!
//! `ln sum exp(x)` is split as `m + l`, `m` the maximum and
//! `l = ln_1p(s)`, `s` the sum of `exp(x - m)` over every value but one
//! maximum; `(x_k - m) - l` is then `x_k`'s log-softmax with its digits,
//! where `x_k - (m + ln(1 + s))` rounds a log-probability of `-3e-8` (f32)
//! or `-8e-18` (f64) to 0 (the onnx backend tests
//! `logsoftmax_small_log_probability_*` pin it).

use candle_core::shape::Dims;
use candle_core::Tensor;

/// `ln(1 + s)` for `s` = the sum of `exp(c)` over a line's max-subtracted
/// values `c` (one of them 0) but its first maximum: the log-sum-exp of the
/// line less its maximum. NaN when a value is NaN or no value is 0 (an
/// infinite maximum).
pub fn log1p_rest(c: impl Iterator<Item = f64>) -> f64 {
    let mut s = 0f64;
    let mut skipped = false;
    let mut nan = false;
    for v in c {
        if v == 0.0 && !skipped {
            skipped = true;
        } else {
            nan |= v.is_nan();
            s += v.exp();
        }
    }
    if !skipped || nan {
        return f64::NAN;
    }
    s.ln_1p()
}

/// `ln(1 + s)` elementwise in candle ops, accurate for tiny `s` (candle has
/// no log1p): `s * ln(u) / (u - 1)` with `u = 1 + s` (Goldberg), and `s`
/// itself where `u` rounds to 1.
pub fn log1p(s: &Tensor) -> candle_core::Result<Tensor> {
    let u = (s + 1.0)?;
    let exact = u.eq(1.0)?;
    let ratio = (s * u.log()?)?.div(&(&u - 1.0)?)?;
    exact.where_cond(s, &ratio)
}

/// `ln(sum(exp(c)))` over `dims` (kept) of max-subtracted `c`, in candle
/// ops: `ln_1p` of the sum over all but one maximum (the other maxima count
/// 1 each, exactly); `ln(sum)` where no value is 0 (an infinite maximum, or
/// every value `-inf`).
pub fn log_sum_exp_centred<D: Dims + Copy>(c: &Tensor, dims: D) -> candle_core::Result<Tensor> {
    let at_max = c.eq(0.0)?.to_dtype(c.dtype())?;
    let e = c.exp()?;
    let maxima = at_max.sum_keepdim(dims)?;
    let rest = (e.mul(&(1.0 - &at_max)?)?.sum_keepdim(dims)? + (&maxima - 1.0)?.relu()?)?;
    let plain = e.sum_keepdim(dims)?.log()?;
    maxima.gt(0.0)?.where_cond(&log1p(&rest)?, &plain)
}
