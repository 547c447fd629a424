//! The portable token: 4-lane arrays of plain Rust, for any CPU. Its lane
//! width is NEON's, so running the kernels at this level on x86 exercises
//! the same tile shapes and edges the NEON build compiles.

use super::{Simd, SimdLevel};

/// Plain Rust over `[f32; 4]` (the compiler vectorises it for the build's
/// baseline, SSE2 on x86-64).
#[derive(Clone, Copy, Debug)]
pub struct Portable(());

impl Portable {
    /// The token: every CPU has this level.
    pub(super) fn new() -> Portable {
        Portable(())
    }
}

impl Simd for Portable {
    const LEVEL: SimdLevel = SimdLevel::Portable;
    const LANES: usize = 4;
    const TILE_ACCUMULATORS: usize = 12;
    const HAS_FMA: bool = false;
    type V = [f32; 4];

    #[inline(always)]
    fn compiled<K: super::WithSimd>(self, k: K) -> K::Output {
        compiled_portable(k)
    }

    #[inline(always)]
    fn zero(self) -> [f32; 4] {
        [0.0; 4]
    }
    #[inline(always)]
    fn splat(self, x: f32) -> [f32; 4] {
        [x; 4]
    }
    #[inline(always)]
    fn fma(self, a: [f32; 4], b: [f32; 4], c: [f32; 4]) -> [f32; 4] {
        // `mul_add` would be a libm call without hardware FMA; the tiles'
        // tolerances allow the extra rounding.
        std::array::from_fn(|i| a[i] * b[i] + c[i])
    }
    #[inline(always)]
    fn add(self, a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
        std::array::from_fn(|i| a[i] + b[i])
    }
    #[inline(always)]
    fn relu(self, v: [f32; 4]) -> [f32; 4] {
        // Keeps NaN (`NaN < 0` is false), unlike `f32::max`.
        v.map(|x| if x < 0.0 { 0.0 } else { x })
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> [f32; 4] {
        // SAFETY: the caller guarantees 4 readable floats.
        unsafe { std::ptr::read_unaligned(p as *const [f32; 4]) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: [f32; 4]) {
        // SAFETY: the caller guarantees 4 writable floats.
        unsafe { std::ptr::write_unaligned(p as *mut [f32; 4], v) }
    }
}

/// `k` in a function of its own ([`Simd::compiled`]).
#[inline(never)]
fn compiled_portable<K: super::WithSimd>(k: K) -> K::Output {
    k.with_simd(Portable(()))
}
