//! Picking an action from a row of `Q_leg`: the argmax and the softmax
//! sample, both aware of `-inf` (actions the observer rules out).

use legible_core::{Error, Result};

/// The index of the largest value, ties to the lowest index; `-inf` values
/// are never picked. `None` if the row is empty or entirely `-inf`.
pub fn argmax_lowest(xs: &[f32]) -> Option<usize> {
    let mut best = None;
    let mut best_v = f32::NEG_INFINITY;
    for (i, &x) in xs.iter().enumerate() {
        if x > best_v {
            best_v = x;
            best = Some(i);
        }
    }
    best
}

/// Samples an index from `softmax(xs / tau)` (computed stably: shifted by
/// the row maximum); `-inf` entries have probability zero. `None` if the row
/// is empty or entirely `-inf`. `tau` must be finite and `> 0`, `xs` free of
/// NaN and `+inf`.
pub fn sample_softmax<R: rand::Rng + ?Sized>(xs: &[f32], tau: f64, rng: &mut R) -> Result<Option<usize>> {
    if !(tau.is_finite() && tau > 0.0) {
        return Err(Error::argument(
            "tau",
            format!("the sampling temperature must be finite and > 0, got {tau}"),
        ));
    }
    if xs.iter().any(|x| x.is_nan() || *x == f32::INFINITY) {
        return Err(Error::argument("q_leg", "values must not be NaN or +inf"));
    }
    let Some(best) = argmax_lowest(xs) else {
        return Ok(None);
    };
    let m = xs[best] as f64;
    let weight = |x: f32| {
        if x == f32::NEG_INFINITY {
            0.0
        } else {
            ((x as f64 - m) / tau).exp()
        }
    };
    // The maximum contributes exp(0) = 1, so total >= 1.
    let total: f64 = xs.iter().map(|&x| weight(x)).sum();
    let mut u = rng.random::<f64>() * total;
    for (i, &x) in xs.iter().enumerate() {
        let w = weight(x);
        if w > 0.0 {
            if u < w {
                return Ok(Some(i));
            }
            u -= w;
        }
    }
    // Rounding left u just above the last positive weight.
    Ok(xs.iter().rposition(|&x| weight(x) > 0.0).or(Some(best)))
}
