//! The aarch64 token: NEON, 4 lanes, 32 vector registers. CI cross-builds
//! it and runs every test at this level and at `portable` under user-mode
//! emulation (`scripts/test-aarch64`); it is not timed there.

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
    const HAS_FMA: bool = true;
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
    #[inline(always)]
    unsafe fn transpose_block(self, s: *const f32, ss: usize, d: *mut f32, ds: usize) {
        // A 4 x 4 block: TRN1/TRN2 on 32-bit lanes pair up rows 0-1 and
        // 2-3, then on 64-bit lanes gather each column.
        // SAFETY: the caller guarantees rows 0..4 of 4 floats at `s` and
        // `d` with strides `ss` and `ds`; NEON as for the impl.
        unsafe {
            let r0 = vld1q_f32(s);
            let r1 = vld1q_f32(s.add(ss));
            let r2 = vld1q_f32(s.add(2 * ss));
            let r3 = vld1q_f32(s.add(3 * ss));
            let t0 = vreinterpretq_f64_f32(vtrn1q_f32(r0, r1));
            let t1 = vreinterpretq_f64_f32(vtrn2q_f32(r0, r1));
            let t2 = vreinterpretq_f64_f32(vtrn1q_f32(r2, r3));
            let t3 = vreinterpretq_f64_f32(vtrn2q_f32(r2, r3));
            vst1q_f32(d, vreinterpretq_f32_f64(vtrn1q_f64(t0, t2)));
            vst1q_f32(d.add(ds), vreinterpretq_f32_f64(vtrn1q_f64(t1, t3)));
            vst1q_f32(d.add(2 * ds), vreinterpretq_f32_f64(vtrn2q_f64(t0, t2)));
            vst1q_f32(d.add(3 * ds), vreinterpretq_f32_f64(vtrn2q_f64(t1, t3)));
        }
    }
}
