//! Batched 2-D transposes on the host: `outer` matrices `[rows, cols]` to
//! `[cols, rows]`, in square blocks of the level's
//! [`Simd::transpose_block`] (8 x 8 in AVX registers, 4 x 4 with NEON's
//! TRN instructions, scalars at the portable level) with scalar edges.
//! Used where a layout changes between NHWC and NCHW (the Conv kernel's
//! output, the Transpose op).

use crate::engine::simd::{dispatch, Simd, WithSimd};

/// `dst[o][c][r] = src[o][r][c]` for `outer` matrices of `rows x cols`.
pub fn transpose_batched(src: &[f32], outer: usize, rows: usize, cols: usize, dst: &mut [f32]) {
    let size = rows * cols;
    assert!(
        src.len() >= outer * size && dst.len() >= outer * size,
        "transpose buffers too short"
    );
    dispatch(Transpose {
        src,
        dst,
        outer,
        rows,
        cols,
    });
}

/// [`transpose_batched`]'s body at one SIMD level.
struct Transpose<'a> {
    src: &'a [f32],
    dst: &'a mut [f32],
    outer: usize,
    rows: usize,
    cols: usize,
}

impl WithSimd for Transpose<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let Transpose {
            src,
            dst,
            outer,
            rows,
            cols,
        } = self;
        let size = rows * cols;
        let n = S::TRANSPOSE_BLOCK;
        let (rb, cb) = (rows / n * n, cols / n * n);
        for o in 0..outer {
            let s = &src[o * size..][..size];
            let d = &mut dst[o * size..][..size];
            let (sp, dp) = (s.as_ptr(), d.as_mut_ptr());
            for r in (0..rb).step_by(n) {
                for c in (0..cb).step_by(n) {
                    // SAFETY: the block's rows `r..r + n < rows` start at
                    // column `c`, `c + n <= cols`, inside `s`; its columns
                    // become rows `c..c + n` of `d` from column `r`, with
                    // `r + n <= rows`, inside `d` (both `rows * cols` long).
                    unsafe { simd.transpose_block(sp.add(r * cols + c), cols, dp.add(c * rows + r), rows) };
                }
            }
            transpose_scalar(s, rows, cols, d, rb, cb);
        }
    }
}

/// The entries with `r >= r0` or `c >= c0` (what the square blocks left).
#[inline(always)]
fn transpose_scalar(s: &[f32], rows: usize, cols: usize, d: &mut [f32], r0: usize, c0: usize) {
    for r in 0..rows {
        let from = if r < r0 { c0 } else { 0 };
        for c in from..cols {
            d[c * rows + r] = s[r * cols + c];
        }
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
            (1, 4, 4),
            (2, 13, 12),
            (1, 5, 9),
        ] {
            let src: Vec<f32> = (0..outer * rows * cols).map(|v| v as f32).collect();
            let mut dst = vec![f32::NAN; src.len()];
            crate::engine::simd::for_each_level(|_| {
                dst.fill(f32::NAN);
                transpose_batched(&src, outer, rows, cols, &mut dst);
                check(&src, &dst, outer, rows, cols);
            });
        }
    }

    fn check(src: &[f32], dst: &[f32], outer: usize, rows: usize, cols: usize) {
        let level = crate::engine::simd::level();
        for o in 0..outer {
            for r in 0..rows {
                for c in 0..cols {
                    assert_eq!(
                        dst[o * rows * cols + c * rows + r],
                        src[o * rows * cols + r * cols + c],
                        "{level}: {outer}x{rows}x{cols} at {o},{r},{c}"
                    );
                }
            }
        }
    }
}
