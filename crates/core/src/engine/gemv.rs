//! GEMV: one row of `x · W` for row-major weights, the kernel a dense layer
//! runs at a few rows (where packing the weights for the tiled kernel costs
//! more than it saves), with FMA and AVX-512 builds picked at run time and
//! large layers split by weight rows across threads.

use super::simd::{Simd, WithSimd};
use super::threads;

/// `out += x · W[:, col0..col0 + out.len()]` for one row, W row-major
/// [K, stride]. Four rows of W per pass over `out`, so the accumulator is
/// loaded and stored a quarter as often. The loop is bound by memory
/// traffic (a 3136 x 512 layer streams 6.4 MB of weights per call, ~25 GB/s
/// on one core here), which is why large layers split their rows across
/// threads (`gemv_row`): each core brings its own bandwidth. Runs at the
/// process's SIMD level (`engine::simd`).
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
        let (k, m, lanes) = (x.len(), out.len(), S::LANES);
        let o = out.as_mut_ptr();
        // SAFETY (every `step` below): `j + n <= m` and rows `r..r + a.len()
        // <= k`; each row of W holds `col0 + m` floats at `row * stride`
        // (checked by `gemv_accumulate`), so every access is inside `out` or
        // `w`.
        let w = w.as_ptr().wrapping_add(col0);
        let k4 = k - k % 4;
        let mut r = 0;
        while r < k4 {
            let a = [x[r], x[r + 1], x[r + 2], x[r + 3]];
            let mut j = 0;
            while j + lanes <= m {
                // SAFETY: see `step`'s comment above.
                unsafe { step::<S, 4, true>(s, o, w, stride, r, a, j, lanes) };
                j += lanes;
            }
            if j < m {
                // SAFETY: as above.
                unsafe { step::<S, 4, false>(s, o, w, stride, r, a, j, m - j) };
            }
            r += 4;
        }
        for (r, &xr) in x.iter().enumerate().skip(k4) {
            let a = [xr];
            let mut j = 0;
            while j + lanes <= m {
                // SAFETY: as above.
                unsafe { step::<S, 1, true>(s, o, w, stride, r, a, j, lanes) };
                j += lanes;
            }
            if j < m {
                // SAFETY: as above.
                unsafe { step::<S, 1, false>(s, o, w, stride, r, a, j, m - j) };
            }
        }
    }
}

/// `n` outputs from `j` (`n <= LANES`, `n == LANES` when `FULL`) of
/// `o += sum_i a[i] * W[r + i]`, W's rows `stride` apart from `w`. A
/// function, not a closure, so that it inlines into the SIMD level's build
/// (a closure is compiled on its own); `A` and `FULL` are constants so
/// that the rows unroll and a whole vector has no mask (a run-time count
/// and check per step cost the batch-1 MLPs ~0.1 us).
///
/// # Safety
/// `o + j .. o + j + n` is writable and each row `r + i` of W readable
/// over `j..j + n`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn step<S: Simd, const A: usize, const FULL: bool>(
    s: S,
    o: *mut f32,
    w: *const f32,
    stride: usize,
    r: usize,
    a: [f32; A],
    j: usize,
    n: usize,
) {
    // SAFETY: the caller's contract (above).
    unsafe {
        let mut acc = if FULL {
            s.load(o.add(j))
        } else {
            s.load_partial(o.add(j), n)
        };
        for (i, &ai) in a.iter().enumerate() {
            let row = w.add((r + i) * stride + j);
            let wv = if FULL { s.load(row) } else { s.load_partial(row, n) };
            acc = s.fma(s.splat(ai), wv, acc);
        }
        if FULL {
            s.store(o.add(j), acc)
        } else {
            s.store_partial(o.add(j), acc, n)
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
    // Blocks of whole groups of 4 rows (the kernel's unroll).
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
