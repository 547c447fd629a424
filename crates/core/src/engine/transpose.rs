//! Batched 2-D transposes on the host: `outer` matrices `[rows, cols]` to
//! `[cols, rows]`, in 8 x 8 blocks (AVX: eight loads, 24 shuffles, eight
//! stores) with scalar edges. Used where a layout changes between NHWC and
//! NCHW (the Conv kernel's output, the Transpose op).

/// `dst[o][c][r] = src[o][r][c]` for `outer` matrices of `rows x cols`.
pub fn transpose_batched(src: &[f32], outer: usize, rows: usize, cols: usize, dst: &mut [f32]) {
    let size = rows * cols;
    assert!(
        src.len() >= outer * size && dst.len() >= outer * size,
        "transpose buffers too short"
    );
    for o in 0..outer {
        let s = &src[o * size..][..size];
        let d = &mut dst[o * size..][..size];
        #[cfg(target_arch = "x86_64")]
        if crate::engine::simd::level() >= crate::engine::simd::SimdLevel::Avx2 {
            // SAFETY: the AVX2 and AVX-512 levels imply AVX (`level()` is
            // supported); `s` and `d` hold `rows x cols` values.
            unsafe { transpose_avx(s, rows, cols, d) };
            continue;
        }
        transpose_scalar(s, rows, cols, d, 0, 0);
    }
}

/// The entries with `r >= r0` or `c >= c0` (what the 8 x 8 blocks left).
fn transpose_scalar(s: &[f32], rows: usize, cols: usize, d: &mut [f32], r0: usize, c0: usize) {
    for r in 0..rows {
        let from = if r < r0 { c0 } else { 0 };
        for c in from..cols {
            d[c * rows + r] = s[r * cols + c];
        }
    }
}

/// [`transpose`] in 8 x 8 AVX blocks, the edges left to [`transpose_scalar`].
///
/// # Safety
/// The CPU supports AVX; `s` and `d` hold `rows * cols` floats each.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn transpose_avx(s: &[f32], rows: usize, cols: usize, d: &mut [f32]) {
    // SAFETY: the caller checked AVX; every load reads `s[(r + i) * cols + c..][..8]` with `r + i < rows` and `c + 8 <= cols`, and every store writes the transposed block inside `d`, which holds `rows * cols` floats.
    unsafe {
        use std::arch::x86_64::*;
        let (rb, cb) = (rows / 8 * 8, cols / 8 * 8);
        let (sp, dp) = (s.as_ptr(), d.as_mut_ptr());
        for r in (0..rb).step_by(8) {
            for c in (0..cb).step_by(8) {
                let ld = |i: usize| _mm256_loadu_ps(sp.add((r + i) * cols + c));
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
                let st = |i: usize, v: __m256| _mm256_storeu_ps(dp.add((c + i) * rows + r), v);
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
        transpose_scalar(s, rows, cols, d, rb, cb);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_index_definition() {
        for (outer, rows, cols) in [
            (1, 1, 1),
            (2, 8, 8),
            (3, 7, 9),
            (1, 16, 24),
            (2, 49, 64),
            (1, 400, 32),
            (1, 3, 17),
        ] {
            let src: Vec<f32> = (0..outer * rows * cols).map(|v| v as f32).collect();
            let mut dst = vec![f32::NAN; src.len()];
            transpose_batched(&src, outer, rows, cols, &mut dst);
            for o in 0..outer {
                for r in 0..rows {
                    for c in 0..cols {
                        assert_eq!(
                            dst[o * rows * cols + c * rows + r],
                            src[o * rows * cols + r * cols + c],
                            "{outer}x{rows}x{cols} at {o},{r},{c}"
                        );
                    }
                }
            }
        }
    }
}
