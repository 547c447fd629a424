//! GEMV: one row of `x · W` for row-major weights, the kernel a dense layer
//! runs at a few rows (where packing the weights for the tiled kernel costs
//! more than it saves), generic over the `Simd` token like every kernel and
//! run at the process's level, with large layers split by weight rows
//! across threads.

use super::simd::{Simd, WithSimd};
use super::threads;

/// `out += x · W[:, col0..col0 + out.len()]` for one row, W row-major
/// [K, stride]. The output is taken in blocks of up to four vectors, each
/// held in registers over all of K (in two or four sets of accumulators,
/// alternate rows of W to each, so that the FMA latency is hidden) and
/// stored once: a Q head of 2 actions is one masked vector for the whole
/// call. (Accumulating in memory, four rows of W per pass, stored and
/// reloaded each partial vector with masked moves, which do not forward
/// to the next load: the CartPole head took 0.54 against 0.38 us.) The
/// layers here are small (`Linear` sends a single row of a layer past
/// 1 MiB to the packed kernel); `gemv_row` splits large ones across
/// threads. Runs at the process's SIMD level (`engine::simd`).
pub(crate) fn gemv_accumulate(x: &[f32], w: &[f32], stride: usize, col0: usize, out: &mut [f32]) {
    let (k, m) = (x.len(), out.len());
    if k == 0 || m == 0 {
        return;
    }
    assert!(
        col0 + m <= stride && w.len() >= (k - 1) * stride + col0 + m,
        "gemv: W is too short for {k} rows of stride {stride}"
    );
    super::simd::dispatch(Gemv {
        x,
        w,
        stride,
        col0,
        out,
    })
}

/// [`gemv_accumulate`]'s arguments, checked: every row `r < x.len()` of W
/// holds `col0 + out.len()` floats at `r * stride`.
struct Gemv<'a> {
    x: &'a [f32],
    w: &'a [f32],
    stride: usize,
    col0: usize,
    out: &'a mut [f32],
}

/// Vectors per block of output columns.
const BLOCK_VECTORS: usize = 4;

impl WithSimd for Gemv<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        let Gemv {
            x,
            w,
            stride,
            col0,
            out,
        } = self;
        let (m, lanes) = (out.len(), S::LANES);
        let o = out.as_mut_ptr();
        let w = w.as_ptr().wrapping_add(col0);
        let mut j = 0;
        while j < m {
            let n = (m - j).min(BLOCK_VECTORS * lanes);
            let full = n % lanes == 0;
            // SAFETY: columns `j..j + n` of `out` exist and every row of W
            // holds them (checked by `gemv_accumulate`), for every arm.
            unsafe {
                let (o, w) = (o.add(j), w.wrapping_add(j));
                match (n.div_ceil(lanes), full) {
                    (1, true) => columns::<S, 1, 4, true>(s, x, w, stride, o, n),
                    (1, false) => columns::<S, 1, 4, false>(s, x, w, stride, o, n),
                    (2, true) => columns::<S, 2, 4, true>(s, x, w, stride, o, n),
                    (2, false) => columns::<S, 2, 4, false>(s, x, w, stride, o, n),
                    (3, true) => columns::<S, 3, 2, true>(s, x, w, stride, o, n),
                    (3, false) => columns::<S, 3, 2, false>(s, x, w, stride, o, n),
                    (_, true) => columns::<S, BLOCK_VECTORS, 2, true>(s, x, w, stride, o, n),
                    (_, false) => columns::<S, BLOCK_VECTORS, 2, false>(s, x, w, stride, o, n),
                }
            }
            j += n;
        }
    }
}

/// `o[..n] += sum_r x[r] * W[r][..n]` in `V` vectors (`n` reaching into
/// the last; all of it when `FULL`), W's rows `stride` apart from `w`,
/// with `SETS` sets of accumulators taking alternate rows. A function, not
/// a closure, so that it inlines into the SIMD level's build (a closure is
/// compiled on its own); `V`, `SETS` and `FULL` are constants so that the
/// loops unroll and a whole vector has no mask.
///
/// # Safety
/// `o..o + n` is readable and writable and each row `r < x.len()` of W
/// readable over `..n`, with `(V - 1) * LANES < n <= V * LANES`.
#[inline(always)]
unsafe fn columns<S: Simd, const V: usize, const SETS: usize, const FULL: bool>(
    s: S,
    x: &[f32],
    w: *const f32,
    stride: usize,
    o: *mut f32,
    n: usize,
) {
    let lanes = S::LANES;
    // Floats of the last vector that are columns.
    let last = n - (V - 1) * lanes;
    // SAFETY: the caller's contract (above): vector `v` covers columns
    // `v * lanes..`, whole but for the last, of `last` floats.
    unsafe {
        let mut acc = [[s.zero(); V]; SETS];
        for (v, a) in acc[0].iter_mut().enumerate() {
            *a = vector::<S, V, FULL>(s, o, v, last);
        }
        let (k, xp) = (x.len(), x.as_ptr());
        let whole = k - k % SETS;
        let mut r = 0;
        while r < whole {
            for (set, acc) in acc.iter_mut().enumerate() {
                let xv = s.splat(*xp.add(r + set));
                let row = w.add((r + set) * stride);
                for (v, a) in acc.iter_mut().enumerate() {
                    *a = s.fma(xv, vector::<S, V, FULL>(s, row, v, last), *a);
                }
            }
            r += SETS;
        }
        for r in whole..k {
            let xv = s.splat(*xp.add(r));
            let row = w.add(r * stride);
            for (v, a) in acc[0].iter_mut().enumerate() {
                *a = s.fma(xv, vector::<S, V, FULL>(s, row, v, last), *a);
            }
        }
        let (sum, rest) = acc.split_at_mut(1);
        for set in rest.iter() {
            for (a, b) in sum[0].iter_mut().zip(set) {
                *a = s.add(*a, *b);
            }
        }
        for (v, &a) in sum[0].iter().enumerate() {
            let p = o.add(v * lanes);
            if FULL || v + 1 < V {
                s.store(p, a)
            } else {
                s.store_partial(p, a, last)
            }
        }
    }
}

/// Vector `v` of `V` from `p`: `last` floats when it is the last and not
/// `FULL`. A function rather than a closure, for the level's build.
///
/// # Safety
/// The floats read are readable (as for [`columns`]).
#[inline(always)]
unsafe fn vector<S: Simd, const V: usize, const FULL: bool>(
    s: S,
    p: *const f32,
    v: usize,
    last: usize,
) -> S::V {
    // SAFETY: the caller's contract.
    unsafe {
        if FULL || v + 1 < V {
            s.load(p.add(v * S::LANES))
        } else {
            s.load_partial(p.add(v * S::LANES), last)
        }
    }
}

/// One row of output, with the rows of W split across threads when the
/// layer is large enough to pay for it: each thread streams one contiguous
/// block of the weights into a partial sum, and the caller adds them. (A
/// split by columns gave each thread every other kilobyte of each row, and
/// two threads took the Nature CNN's 3136 x 512 layer from 252 to only
/// 186 us.)
pub fn gemv_row(x: &[f32], w: &[f32], m: usize, out: &mut [f32]) {
    let k = x.len();
    let threads = threads::threads_for(k * m);
    // Blocks of whole groups of 4 rows (the accumulator sets).
    let block = k.div_ceil(threads.max(1)).div_ceil(4) * 4;
    if threads <= 1 || block >= k {
        gemv_accumulate(x, w, m, 0, out);
        return;
    }
    let parts = k.div_ceil(block);
    let partials: Vec<std::sync::Mutex<Vec<f32>>> =
        (1..parts).map(|_| std::sync::Mutex::new(vec![0f32; m])).collect();
    let first = std::sync::Mutex::new(&mut *out);
    threads::for_each_part(parts, k * m, |i| {
        let r0 = i * block;
        let rows = block.min(k - r0);
        let (x, w) = (&x[r0..r0 + rows], &w[r0 * m..(r0 + rows) * m]);
        if i == 0 {
            let mut out = first.lock().unwrap_or_else(|e| e.into_inner());
            gemv_accumulate(x, w, m, 0, &mut out);
        } else {
            let mut part = partials[i - 1].lock().unwrap_or_else(|e| e.into_inner());
            gemv_accumulate(x, w, m, 0, &mut part);
        }
    });
    for part in partials {
        let part = part.into_inner().unwrap_or_else(|e| e.into_inner());
        for (o, p) in out.iter_mut().zip(&part) {
            *o += p;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::simd;

    /// Every column-block shape (1 to 4 vectors, whole or cut, at every
    /// level's width), K not a multiple of the accumulator sets, a column
    /// offset and a stride wider than the columns, against f64 sums; the
    /// floats around the output must survive.
    #[test]
    fn matches_reference_at_every_level() {
        let mut seed = 7u32;
        let mut next = || {
            seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
            (seed >> 8) as f32 / (1 << 24) as f32 - 0.5
        };
        for &(k, m) in &[
            (1, 1),
            (84, 2),
            (120, 84),
            (4, 120),
            (7, 9),
            (5, 16),
            (33, 64),
            (13, 65),
            (64, 200),
        ] {
            for (col0, extra) in [(0, 0), (3, 5)] {
                let stride = col0 + m + extra;
                let x: Vec<f32> = (0..k).map(|_| next()).collect();
                let w: Vec<f32> = (0..k * stride).map(|_| next()).collect();
                let start: Vec<f32> = (0..m).map(|_| next()).collect();
                let want: Vec<f64> = (0..m)
                    .map(|j| {
                        start[j] as f64
                            + (0..k)
                                .map(|r| x[r] as f64 * w[r * stride + col0 + j] as f64)
                                .sum::<f64>()
                    })
                    .collect();
                simd::for_each_level(|level| {
                    let mut out = vec![9f32; m + 2];
                    out[1..=m].copy_from_slice(&start);
                    gemv_accumulate(&x, &w, stride, col0, &mut out[1..=m]);
                    assert_eq!(
                        (out[0], out[m + 1]),
                        (9.0, 9.0),
                        "{level} k={k} m={m}: wrote outside"
                    );
                    for j in 0..m {
                        let (g, e) = (out[1 + j] as f64, want[j]);
                        assert!(
                            (g - e).abs() <= 1e-5 * (1.0 + e.abs()),
                            "{level} k={k} m={m} col {j}: {g} vs {e}"
                        );
                    }
                });
            }
        }
    }

    /// NaN and infinities in x reach every output column they multiply.
    #[test]
    fn non_finite_inputs_propagate() {
        for bad in [f32::NAN, f32::INFINITY] {
            let (k, m) = (9, 20);
            let mut x = vec![0.5f32; k];
            x[4] = bad;
            let w = vec![1f32; k * m];
            simd::for_each_level(|level| {
                let mut out = vec![0f32; m];
                gemv_accumulate(&x, &w, m, 0, &mut out);
                assert!(out.iter().all(|v| !v.is_finite()), "{level}: {out:?}");
            });
        }
    }
}
