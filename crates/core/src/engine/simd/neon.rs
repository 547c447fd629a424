//! The aarch64 token: NEON, 4 lanes, 32 vector registers. Not built or run
//! on the project's x86-64 CI; the portable level runs the same generic
//! kernels at the same lane width there (see the README).

use std::arch::aarch64::*;

use super::{Simd, SimdLevel, WithSimd};

/// ARM NEON. Made only by `simd::dispatch` (at the NEON level).
#[derive(Clone, Copy, Debug)]
pub struct Neon(());

/// `k` compiled for NEON.
///
/// # Safety
/// The CPU has NEON.
#[target_feature(enable = "neon")]
#[inline(never)]
pub(super) unsafe fn on_neon<K: WithSimd>(k: K) -> K::Output {
    k.with_simd(Neon(()))
}

// SAFETY (every block below): a `Neon` token exists only inside `on_neon`,
// which runs where the CPU has NEON.
impl Simd for Neon {
    const LEVEL: SimdLevel = SimdLevel::Neon;
    const LANES: usize = 4;
    const TILE_ACCUMULATORS: usize = 24;
    type V = float32x4_t;

    #[inline(always)]
    fn compiled<K: WithSimd>(self, k: K) -> K::Output {
        // SAFETY: this token exists, so the CPU has NEON.
        unsafe { on_neon(k) }
    }

    #[inline(always)]
    fn zero(self) -> float32x4_t {
        // SAFETY: see the impl's comment.
        unsafe { vdupq_n_f32(0.0) }
    }
    #[inline(always)]
    fn splat(self, x: f32) -> float32x4_t {
        // SAFETY: see the impl's comment.
        unsafe { vdupq_n_f32(x) }
    }
    #[inline(always)]
    fn fma(self, a: float32x4_t, b: float32x4_t, c: float32x4_t) -> float32x4_t {
        // vfmaq_f32(c, a, b) = c + a * b.
        // SAFETY: see the impl's comment.
        unsafe { vfmaq_f32(c, a, b) }
    }
    #[inline(always)]
    fn add(self, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        // SAFETY: see the impl's comment.
        unsafe { vaddq_f32(a, b) }
    }
    #[inline(always)]
    fn relu(self, v: float32x4_t) -> float32x4_t {
        // FMAX returns NaN when either operand is NaN.
        // SAFETY: see the impl's comment.
        unsafe { vmaxq_f32(v, vdupq_n_f32(0.0)) }
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> float32x4_t {
        // SAFETY: the caller guarantees 4 readable floats.
        unsafe { vld1q_f32(p) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: float32x4_t) {
        // SAFETY: the caller guarantees 4 writable floats.
        unsafe { vst1q_f32(p, v) }
    }
}
