//! Elementwise `exp`, sigmoid and tanh over f32 slices, written so that
//! the compiler vectorises them (no libm calls, no branches).
//!
//! libm's `expf` is a call per value, about 10-20 ns each; a recurrent
//! layer at batch 64 evaluates thousands of gates per step. This is
//! Cephes' `expf` (range reduction by `ln 2`, a degree-5 polynomial,
//! scaling by `2^n` through the exponent bits): within 2 ulp of the exact
//! value on `[-87, 88]`, and `0` / `+inf`-free clamping outside. The slice
//! loops go through [`dispatch`] like every kernel: the same scalar
//! source, vectorised by the compiler for each level.

use crate::engine::simd::{dispatch, Simd, WithSimd};

/// `e^x` for one value (inlined into the slice loops).
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    // Round to nearest by the 1.5 * 2^23 trick: plain adds, which vectorise
    // on every x86-64 (`floor` needs SSE4.1 and became a libm call).
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.3, 88.3);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = x - n * C1 - n * C2;
    let p = 1.987_569_1e-4_f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    y * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// `1 / (1 + e^-x)`.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// `tanh(x) = 1 - 2 / (e^(2x) + 1)`, exact to a few ulp away from 0 and
/// switched to `x` itself near 0 (where the subtraction would cancel).
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let t = 1.0 - 2.0 / (exp(2.0 * x) + 1.0);
    // Below |x| = 2^-12, tanh(x) = x to f32 precision.
    if x.abs() < 2.441_406_2e-4 {
        x
    } else {
        t
    }
}

/// `f` over a slice in place, compiled at the thread's SIMD level
/// ([`dispatch`]), where the compiler vectorises the scalar source for that
/// instruction set.
struct Map<'a, F: Fn(f32) -> f32>(&'a mut [f32], F);

impl<F: Fn(f32) -> f32> WithSimd for Map<'_, F> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let Map(v, f) = self;
        v.iter_mut().for_each(|x| *x = f(*x));
    }
}

/// [`sigmoid`] over a slice, in place.
pub fn sigmoid_slice(v: &mut [f32]) {
    dispatch(Map(v, sigmoid));
}

/// [`tanh`] over a slice, in place.
pub fn tanh_slice(v: &mut [f32]) {
    dispatch(Map(v, tanh));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn close_to_libm_over_the_useful_range() {
        let mut worst = (0f64, 0f64, 0f64);
        for i in -40_000..=40_000 {
            let x = i as f32 * 0.002;
            let e = (exp(x) as f64 - (x as f64).exp()).abs() / (x as f64).exp();
            let s = (sigmoid(x) as f64 - 1.0 / (1.0 + (-(x as f64)).exp())).abs();
            let t = (tanh(x) as f64 - (x as f64).tanh()).abs();
            worst = (worst.0.max(e), worst.1.max(s), worst.2.max(t));
        }
        assert!(worst.0 < 3e-7, "exp relative error {}", worst.0);
        assert!(
            worst.1 < 2e-7 && worst.2 < 4e-7,
            "sigmoid {} tanh {}",
            worst.1,
            worst.2
        );
        // Far out: saturates, never NaN or inf.
        for x in [-1e30f32, -200.0, -88.0, 89.0, 200.0, 1e30] {
            assert!(
                exp(x).is_finite() && (0.0..=1.0).contains(&sigmoid(x)) && tanh(x).abs() <= 1.0,
                "{x}"
            );
        }
        assert_eq!(tanh(1e-6), 1e-6);
    }

    /// The slice functions give the scalar functions' values at every level.
    #[test]
    fn slices_match_the_scalar_functions_at_every_level() {
        let x: Vec<f32> = (-300..300)
            .map(|i| i as f32 * 0.07)
            .chain([f32::NAN, 1e30, -1e30])
            .collect();
        crate::engine::simd::for_each_level(|level| {
            let (mut s, mut t) = (x.clone(), x.clone());
            sigmoid_slice(&mut s);
            tanh_slice(&mut t);
            for (i, &v) in x.iter().enumerate() {
                let (ws, wt) = (sigmoid(v), tanh(v));
                assert!(
                    s[i] == ws || (ws.is_nan() && s[i].is_nan()),
                    "{level}: sigmoid({v})"
                );
                assert!(t[i] == wt || (wt.is_nan() && t[i].is_nan()), "{level}: tanh({v})");
            }
        });
    }
}
