//! The x86-64 tokens: AVX-512F (16 lanes) and AVX2 + FMA (8 lanes).

use std::arch::x86_64::*;

use super::{Simd, SimdLevel, WithSimd};

/// AVX-512F with AVX2 and FMA: 16 lanes, 32 zmm registers. Made only by
/// `simd::dispatch` (at the AVX-512 level), so holding one means the CPU
/// has the features.
#[derive(Clone, Copy, Debug)]
pub struct Avx512(());

/// AVX2 and FMA (x86-64-v3): 8 lanes, 16 ymm registers. Made only by
/// `simd::dispatch` (at the AVX2 level).
#[derive(Clone, Copy, Debug)]
pub struct Avx2(());

/// `k` compiled for AVX-512.
///
/// # Safety
/// The CPU has AVX-512F, AVX2 and FMA.
#[target_feature(enable = "avx512f,avx2,fma")]
#[inline(never)]
pub(super) unsafe fn on_avx512<K: WithSimd>(k: K) -> K::Output {
    k.with_simd(Avx512(()))
}

/// `k` compiled for AVX2 and FMA.
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
#[inline(never)]
pub(super) unsafe fn on_avx2<K: WithSimd>(k: K) -> K::Output {
    k.with_simd(Avx2(()))
}

// SAFETY (every block below): an `Avx512` token exists only inside
// `on_avx512`, which runs where the CPU has AVX-512F, AVX2 and FMA.
impl Simd for Avx512 {
    const LEVEL: SimdLevel = SimdLevel::Avx512;
    const LANES: usize = 16;
    const TILE_ACCUMULATORS: usize = 24;
    const HAS_FMA: bool = true;
    const TRANSPOSE_BLOCK: usize = 8;
    type V = __m512;

    #[inline(always)]
    fn compiled<K: WithSimd>(self, k: K) -> K::Output {
        // SAFETY: this token exists, so the CPU has the features.
        unsafe { on_avx512(k) }
    }

    #[inline(always)]
    fn zero(self) -> __m512 {
        // SAFETY: see the impl's comment.
        unsafe { _mm512_setzero_ps() }
    }
    #[inline(always)]
    fn splat(self, x: f32) -> __m512 {
        // SAFETY: see the impl's comment.
        unsafe { _mm512_set1_ps(x) }
    }
    #[inline(always)]
    fn fma(self, a: __m512, b: __m512, c: __m512) -> __m512 {
        // SAFETY: see the impl's comment.
        unsafe { _mm512_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn add(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: see the impl's comment.
        unsafe { _mm512_add_ps(a, b) }
    }
    #[inline(always)]
    fn relu(self, v: __m512) -> __m512 {
        // MAXPS returns its second operand when either is NaN: 0 first
        // keeps a NaN `v` (`max_ps(v, 0)` would turn it into 0).
        // SAFETY: see the impl's comment.
        unsafe { _mm512_max_ps(_mm512_setzero_ps(), v) }
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> __m512 {
        // SAFETY: the caller guarantees 16 readable floats; features as above.
        unsafe { _mm512_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: __m512) {
        // SAFETY: the caller guarantees 16 writable floats; features as above.
        unsafe { _mm512_storeu_ps(p, v) }
    }
    #[inline(always)]
    unsafe fn load_partial(self, p: *const f32, n: usize) -> __m512 {
        // SAFETY: the mask touches only the first `n` floats, which the
        // caller guarantees readable (masked-off lanes do not fault).
        unsafe { _mm512_maskz_loadu_ps(((1u32 << n) - 1) as u16, p) }
    }
    #[inline(always)]
    unsafe fn store_partial(self, p: *mut f32, v: __m512, n: usize) {
        // SAFETY: as for `load_partial`, writing.
        unsafe { _mm512_mask_storeu_ps(p, ((1u32 << n) - 1) as u16, v) }
    }
    #[inline(always)]
    unsafe fn transpose_block(self, s: *const f32, ss: usize, d: *mut f32, ds: usize) {
        // SAFETY: the caller's rows as for `Avx2`'s; AVX-512 implies AVX.
        unsafe { transpose_8x8_avx(s, ss, d, ds) }
    }
}

/// `-1` (all bits) for the first `n` of 8 lanes, read from `MASKS[8 - n..]`.
static MASKS: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];

// SAFETY (every block below): an `Avx2` token exists only inside `on_avx2`
// (or `on_avx512`'s callers never make one), which runs where the CPU has
// AVX2 and FMA.
impl Avx2 {
    #[inline(always)]
    fn mask(self, n: usize) -> __m256i {
        // SAFETY: `8 - n` is in 1..=8 for `n < 8`, so 8 ints from there
        // lie inside `MASKS`; AVX as for the impl below.
        unsafe { _mm256_loadu_si256(MASKS.as_ptr().add(8 - n) as *const __m256i) }
    }
}

impl Simd for Avx2 {
    const LEVEL: SimdLevel = SimdLevel::Avx2;
    const LANES: usize = 8;
    const TILE_ACCUMULATORS: usize = 12;
    const HAS_FMA: bool = true;
    const TRANSPOSE_BLOCK: usize = 8;
    type V = __m256;

    #[inline(always)]
    fn compiled<K: WithSimd>(self, k: K) -> K::Output {
        // SAFETY: this token exists, so the CPU has the features.
        unsafe { on_avx2(k) }
    }

    #[inline(always)]
    fn zero(self) -> __m256 {
        // SAFETY: see the comment above `impl Avx2`.
        unsafe { _mm256_setzero_ps() }
    }
    #[inline(always)]
    fn splat(self, x: f32) -> __m256 {
        // SAFETY: as above.
        unsafe { _mm256_set1_ps(x) }
    }
    #[inline(always)]
    fn fma(self, a: __m256, b: __m256, c: __m256) -> __m256 {
        // SAFETY: as above.
        unsafe { _mm256_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn add(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: as above.
        unsafe { _mm256_add_ps(a, b) }
    }
    #[inline(always)]
    fn relu(self, v: __m256) -> __m256 {
        // 0 first: MAXPS returns its second operand (`v`) on NaN.
        // SAFETY: as above.
        unsafe { _mm256_max_ps(_mm256_setzero_ps(), v) }
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> __m256 {
        // SAFETY: the caller guarantees 8 readable floats; features as above.
        unsafe { _mm256_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: __m256) {
        // SAFETY: the caller guarantees 8 writable floats; features as above.
        unsafe { _mm256_storeu_ps(p, v) }
    }
    #[inline(always)]
    unsafe fn load_partial(self, p: *const f32, n: usize) -> __m256 {
        // SAFETY: VMASKMOVPS touches only the first `n` lanes (masked-off
        // lanes do not fault), which the caller guarantees readable.
        unsafe { _mm256_maskload_ps(p, self.mask(n)) }
    }
    #[inline(always)]
    unsafe fn store_partial(self, p: *mut f32, v: __m256, n: usize) {
        // SAFETY: as for `load_partial`, writing.
        unsafe { _mm256_maskstore_ps(p, self.mask(n), v) }
    }
    #[inline(always)]
    unsafe fn transpose_block(self, s: *const f32, ss: usize, d: *mut f32, ds: usize) {
        // SAFETY: the caller guarantees the block's rows; AVX2 implies AVX.
        unsafe { transpose_8x8_avx(s, ss, d, ds) }
    }
}

/// One 8 x 8 block transposed in AVX registers: eight loads, 24 shuffles,
/// eight stores.
///
/// # Safety
/// The CPU has AVX; rows `r < 8` of 8 floats at `s + r * ss` are readable
/// and at `d + r * ds` writable.
#[inline(always)]
unsafe fn transpose_8x8_avx(s: *const f32, ss: usize, d: *mut f32, ds: usize) {
    // SAFETY: the caller's guarantees, row by row.
    unsafe {
        let ld = |i: usize| _mm256_loadu_ps(s.add(i * ss));
        let (r0, r1, r2, r3) = (ld(0), ld(1), ld(2), ld(3));
        let (r4, r5, r6, r7) = (ld(4), ld(5), ld(6), ld(7));
        let t0 = _mm256_unpacklo_ps(r0, r1);
        let t1 = _mm256_unpackhi_ps(r0, r1);
        let t2 = _mm256_unpacklo_ps(r2, r3);
        let t3 = _mm256_unpackhi_ps(r2, r3);
        let t4 = _mm256_unpacklo_ps(r4, r5);
        let t5 = _mm256_unpackhi_ps(r4, r5);
        let t6 = _mm256_unpacklo_ps(r6, r7);
        let t7 = _mm256_unpackhi_ps(r6, r7);
        let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        let st = |i: usize, v: __m256| _mm256_storeu_ps(d.add(i * ds), v);
        st(0, _mm256_permute2f128_ps::<0x20>(u0, u4));
        st(1, _mm256_permute2f128_ps::<0x20>(u1, u5));
        st(2, _mm256_permute2f128_ps::<0x20>(u2, u6));
        st(3, _mm256_permute2f128_ps::<0x20>(u3, u7));
        st(4, _mm256_permute2f128_ps::<0x31>(u0, u4));
        st(5, _mm256_permute2f128_ps::<0x31>(u1, u5));
        st(6, _mm256_permute2f128_ps::<0x31>(u2, u6));
        st(7, _mm256_permute2f128_ps::<0x31>(u3, u7));
    }
}
