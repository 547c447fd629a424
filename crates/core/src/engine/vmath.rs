//! Elementwise `exp`, sigmoid and tanh over f32 slices, written so that
//! the compiler vectorises them (no libm calls, no branches).
//!
//! libm's `expf` is a call per value, about 10-20 ns each; a recurrent
//! layer at batch 64 evaluates thousands of gates per step. This is
//! Cephes' `expf` (range reduction by `ln 2`, a degree-5 polynomial,
//! scaling by `2^n` through the exponent bits): within 2 ulp of the exact
//! value on `[-87, 88]`, and `0` / `+inf`-free clamping outside. The slice
//! loops are compiled per SIMD level (`engine::simd::level`): the same
//! scalar source, vectorised by the compiler for each.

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

macro_rules! slice_fn {
    ($(#[$doc:meta])* $name:ident, $f:ident) => {
        $(#[$doc])*
        pub fn $name(v: &mut [f32]) {
            #[cfg(target_arch = "x86_64")]
            {
                /// The slice function compiled for AVX-512.
                ///
                /// # Safety
                /// The CPU supports AVX-512F, AVX2 and FMA.
                #[target_feature(enable = "avx512f,avx2,fma")]
                unsafe fn wide(v: &mut [f32]) {
                    v.iter_mut().for_each(|x| *x = $f(*x));
                }
                /// The slice function compiled for AVX2 and FMA.
                ///
                /// # Safety
                /// The CPU supports AVX2 and FMA.
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2(v: &mut [f32]) {
                    v.iter_mut().for_each(|x| *x = $f(*x));
                }
                use crate::engine::simd::{level, SimdLevel};
                match level() {
                    // SAFETY: `level()` returns only levels the CPU supports.
                    SimdLevel::Avx512 => return unsafe { wide(v) },
                    // SAFETY: as above.
                    SimdLevel::Avx2 => return unsafe { avx2(v) },
                    _ => {}
                }
            }
            v.iter_mut().for_each(|x| *x = $f(*x));
        }
    };
}

slice_fn!(
    /// [`sigmoid`] over a slice, in place.
    sigmoid_slice,
    sigmoid
);
slice_fn!(
    /// [`tanh`] over a slice, in place.
    tanh_slice,
    tanh
);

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
}
