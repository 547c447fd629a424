//! im2col for the Conv fast path: unfold one group's input `[cg, h, w]`
//! into `col[(c, ki, kj), (oh, ow)]` (row-major, `cg*kh*kw` rows of
//! `oh*ow`), zeros where a tap falls in the padding.
//!
//! Every row is a set of `oh` segments of (up to) `ow` values read from one
//! input row each. With a horizontal stride `s > 1` those reads are strided;
//! to keep them contiguous the input rows are first split into their `s`
//! phases (`x[r][q], x[r][q+s], ...`), so that tap `kj` reads a contiguous
//! run of one phase. Segments are short (7 to 20 values in the Nature CNN),
//! so they are copied with fixed-size moves rather than `memcpy` calls.

use super::geometry::Axis;
use crate::engine::simd::{dispatch, Simd, WithSimd};

/// `dst = src` for short slices of equal length, without a `memcpy` call.
/// Every move has a length known at compile time (`t..t + 16`): a range
/// like `n - 16..` compiles to a `memcpy` call, which profiles showed.
#[inline(always)]
pub(super) fn copy_short(dst: &mut [f32], src: &[f32]) {
    let n = dst.len().min(src.len());
    let (dst, src) = (&mut dst[..n], &src[..n]);
    macro_rules! mv {
        ($at:expr, $len:literal) => {{
            let t = $at;
            dst[t..t + $len].copy_from_slice(&src[t..t + $len]);
        }};
    }
    if n >= 16 {
        let mut t = 0;
        while t + 16 <= n {
            mv!(t, 16);
            t += 16;
        }
        if t < n {
            // The last 16, overlapping what was already copied.
            mv!(n - 16, 16);
        }
    } else if n >= 8 {
        mv!(0, 8);
        mv!(n - 8, 8);
    } else if n >= 4 {
        mv!(0, 4);
        mv!(n - 4, 4);
    } else if n >= 2 {
        mv!(0, 2);
        mv!(n - 2, 2);
    } else if n == 1 {
        dst[0] = src[0];
    }
}

/// Split each of the `rows` rows of width `w` into `s` phases: the output
/// row `r` is `[s, pw]` with `pw = ceil(w / s)`, phase `q` holding
/// `x[r][q], x[r][q + s], ...` (a short phase's last slot is left as is).
#[inline(always)]
fn deinterleave(x: &[f32], w: usize, s: usize, out: &mut [f32]) {
    let pw = w.div_ceil(s);
    for (src, dst) in x.chunks_exact(w).zip(out.chunks_exact_mut(s * pw)) {
        match s {
            2 => {
                let (a, b) = dst.split_at_mut(pw);
                for ((x0, x1), ch) in a.iter_mut().zip(b.iter_mut()).zip(src.chunks_exact(2)) {
                    *x0 = ch[0];
                    *x1 = ch[1];
                }
                if w % 2 == 1 {
                    a[pw - 1] = src[w - 1];
                }
            }
            4 => {
                let (a, rest) = dst.split_at_mut(pw);
                let (b, rest) = rest.split_at_mut(pw);
                let (c, d) = rest.split_at_mut(pw);
                for ((((x0, x1), x2), x3), ch) in a
                    .iter_mut()
                    .zip(b.iter_mut())
                    .zip(c.iter_mut())
                    .zip(d.iter_mut())
                    .zip(src.chunks_exact(4))
                {
                    *x0 = ch[0];
                    *x1 = ch[1];
                    *x2 = ch[2];
                    *x3 = ch[3];
                }
                let full = w / 4;
                for (q, &v) in src[full * 4..].iter().enumerate() {
                    dst[q * pw + full] = v;
                }
            }
            _ => {
                for (i, &v) in src.iter().enumerate() {
                    dst[(i % s) * pw + i / s] = v;
                }
            }
        }
    }
}

/// Unfold `x` (`[cg, h, w]`, `h`/`w` the axes' input sizes) into `col`
/// (`cg*kh*kw` rows of `oh*ow` values, row `r` at `col[r * ld..]`, so
/// several images can share one buffer side by side). `phases` is
/// scratch space for the deinterleaved input when the horizontal stride is
/// above 1.
pub(super) fn im2col(
    x: &[f32],
    cg: usize,
    ah: &Axis,
    aw: &Axis,
    col: &mut [f32],
    ld: usize,
    phases: &mut Vec<f32>,
) {
    dispatch(Im2col {
        x,
        cg,
        ah,
        aw,
        col,
        ld,
        phases,
    });
}

/// [`im2col`] at the thread's SIMD level: the copies are plain slices,
/// which the compiler turns into the level's widest moves.
struct Im2col<'a> {
    x: &'a [f32],
    cg: usize,
    ah: &'a Axis,
    aw: &'a Axis,
    col: &'a mut [f32],
    ld: usize,
    phases: &'a mut Vec<f32>,
}

impl WithSimd for Im2col<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        im2col_impl(self.x, self.cg, self.ah, self.aw, self.col, self.ld, self.phases)
    }
}

#[inline(always)]
fn im2col_impl(
    x: &[f32],
    cg: usize,
    ah: &Axis,
    aw: &Axis,
    col: &mut [f32],
    ld: usize,
    phases: &mut Vec<f32>,
) {
    let (h, w) = (ah.input, aw.input);
    let s = aw.stride;
    // Source rows of width `rw`: the input itself, or its phases.
    let (src, rw): (&[f32], usize) = if s == 1 {
        (&x[..cg * h * w], w)
    } else {
        let rw = s * w.div_ceil(s);
        if phases.len() < cg * h * rw {
            phases.resize(cg * h * rw, 0.0);
        }
        deinterleave(&x[..cg * h * w], w, s, &mut phases[..cg * h * rw]);
        (&phases[..cg * h * rw], rw)
    };
    let pw = rw / s;
    let (oh, ow) = (ah.out, aw.out);
    // Each tap's valid output range, once per call rather than per channel
    // (the divisions showed in profiles of small convs), on the stack for
    // kernels of up to TAPS taps per axis. Indexed in the loops below: the
    // iterator form measured 3-5% slower on the tunnel-like net.
    const TAPS: usize = 16;
    let mut h_valid = [(0usize, 0usize); TAPS];
    let mut w_valid = [(0usize, 0usize); TAPS];
    let cached = ah.kernel <= TAPS && aw.kernel <= TAPS;
    if cached {
        for (k, v) in h_valid.iter_mut().enumerate().take(ah.kernel) {
            *v = ah.valid_outputs(k);
        }
        for (k, v) in w_valid.iter_mut().enumerate().take(aw.kernel) {
            *v = aw.valid_outputs(k);
        }
    }
    let mut rows = col.chunks_mut(ld).map(|r| &mut r[..oh * ow]);
    for c in 0..cg {
        let plane = &src[c * h * rw..][..h * rw];
        #[allow(clippy::needless_range_loop)]
        for ki in 0..ah.kernel {
            let (oh_lo, oh_hi) = if cached { h_valid[ki] } else { ah.valid_outputs(ki) };
            #[allow(clippy::needless_range_loop)]
            for kj in 0..aw.kernel {
                let Some(row) = rows.next() else { return };
                let (lo, hi) = if cached { w_valid[kj] } else { aw.valid_outputs(kj) };
                if lo == hi || oh_lo == oh_hi {
                    row.fill(0.0);
                    continue;
                }
                row[..oh_lo * ow].fill(0.0);
                row[oh_hi * ow..].fill(0.0);
                // Input column of output `o` is `o*s + t`: phase `t mod s`,
                // index `o + t div s` within it.
                let t = (kj * aw.dilation) as isize - aw.pad_begin as isize;
                let phase = t.rem_euclid(s as isize) as usize;
                let start = phase * pw + (lo as isize + t.div_euclid(s as isize)) as usize;
                let n = hi - lo;
                let step = ah.stride * rw;
                let mut at = (oh_lo * ah.stride + ki * ah.dilation - ah.pad_begin) * rw + start;
                let segs = row[oh_lo * ow..oh_hi * ow].chunks_exact_mut(ow);
                if lo == 0 && hi == ow {
                    for seg in segs {
                        copy_short(seg, &plane[at..at + n]);
                        at += step;
                    }
                } else {
                    for seg in segs {
                        seg[..lo].fill(0.0);
                        seg[hi..].fill(0.0);
                        copy_short(&mut seg[lo..hi], &plane[at..at + n]);
                        at += step;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The obvious im2col.
    fn naive(x: &[f32], cg: usize, h: usize, w: usize, ah: &Axis, aw: &Axis) -> Vec<f32> {
        let (oh, ow) = (ah.out, aw.out);
        let mut col = vec![f32::NAN; cg * ah.kernel * aw.kernel * oh * ow];
        for c in 0..cg {
            for ki in 0..ah.kernel {
                for kj in 0..aw.kernel {
                    let row = (c * ah.kernel + ki) * aw.kernel + kj;
                    for i in 0..oh {
                        for j in 0..ow {
                            let r = (i * ah.stride + ki * ah.dilation) as isize - ah.pad_begin as isize;
                            let q = (j * aw.stride + kj * aw.dilation) as isize - aw.pad_begin as isize;
                            let inside = r >= 0 && q >= 0 && r < h as isize && q < w as isize;
                            col[(row * oh + i) * ow + j] = if inside {
                                x[(c * h + r as usize) * w + q as usize]
                            } else {
                                0.0
                            };
                        }
                    }
                }
            }
        }
        col
    }

    fn axis(
        input: usize,
        kernel: usize,
        stride: usize,
        dilation: usize,
        pb: usize,
        pe: usize,
    ) -> Option<Axis> {
        let extent = (kernel - 1) * dilation + 1;
        let padded = input + pb + pe;
        (padded >= extent).then(|| Axis {
            input,
            out: (padded - extent) / stride + 1,
            kernel,
            stride,
            dilation,
            pad_begin: pb,
            pad_end: pe,
        })
    }

    /// At every SIMD level the CPU has (the copies compile per level).
    #[test]
    fn matches_naive() {
        crate::engine::simd::for_each_level(|_| matches_naive_at_this_level());
    }

    fn matches_naive_at_this_level() {
        let mut cases = 0;
        let mut phases = Vec::new();
        for (h, w) in [(1, 7), (5, 5), (9, 11), (20, 20), (84, 84)] {
            for kernel in [1, 2, 3, 4, 8] {
                for stride in [1, 2, 3, 4, 5] {
                    for dilation in [1, 2] {
                        for (pb, pe) in [(0, 0), (1, 1), (2, 0), (0, 3)] {
                            let (Some(ah), Some(aw)) = (
                                axis(
                                    h,
                                    if h == 1 { 1 } else { kernel },
                                    stride,
                                    dilation,
                                    pb * (h > 1) as usize,
                                    pe,
                                ),
                                axis(w, kernel, stride, dilation, pb, pe),
                            ) else {
                                continue;
                            };
                            let cg = 2;
                            let x: Vec<f32> = (0..cg * h * w).map(|v| v as f32 + 1.0).collect();
                            let mut col = vec![f32::NAN; cg * ah.kernel * aw.kernel * ah.out * aw.out];
                            let ld = ah.out * aw.out;
                            im2col(&x, cg, &ah, &aw, &mut col, ld, &mut phases);
                            let want = naive(&x, cg, h, w, &ah, &aw);
                            assert_eq!(col, want, "{ah:?} {aw:?}");
                            // Rows further apart, as when images share a buffer.
                            let wide = ld + 3;
                            let rows = cg * ah.kernel * aw.kernel;
                            let mut col = vec![f32::NAN; rows * wide];
                            im2col(
                                &x,
                                cg,
                                &ah,
                                &aw,
                                &mut col[..(rows - 1) * wide + ld],
                                wide,
                                &mut phases,
                            );
                            for (r, got) in col.chunks(wide).enumerate() {
                                assert_eq!(&got[..ld], &want[r * ld..][..ld], "ld {wide} {ah:?} {aw:?}");
                                assert!(got[ld..].iter().all(|v| v.is_nan()), "wrote past row {r}");
                            }
                            cases += 1;
                        }
                    }
                }
            }
        }
        assert!(cases > 500, "{cases}");
    }
}
