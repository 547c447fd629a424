//! GEMV: one row of `x · W` for row-major weights, the kernel a dense layer
//! runs at a few rows (where packing the weights for the tiled kernel costs
//! more than it saves), with FMA and AVX-512 builds picked at run time and
//! large layers split by weight rows across threads.

use super::threads;

/// `out += x · W[:, col0..col0 + out.len()]` for one row, W row-major
/// [K, stride]. Four rows of W per pass over `out`, so the accumulator is
/// loaded and stored a quarter as often. The loop is bound by memory
/// traffic (a 3136 x 512 layer streams 6.4 MB of weights per call, ~25 GB/s
/// on one core here), which is why large layers split their rows across
/// threads (`gemv_row`): each core brings its own bandwidth.
pub(crate) fn gemv_accumulate(x: &[f32], w: &[f32], stride: usize, col0: usize, out: &mut [f32]) {
    debug_assert!(col0 + out.len() <= stride && w.len() >= x.len() * stride);
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the features the function is built for.
            unsafe { gemv_accumulate_avx512(x, w, stride, col0, out) };
            return;
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: as above.
            unsafe { gemv_accumulate_avx2(x, w, stride, col0, out) };
            return;
        }
    }
    gemv_accumulate_portable(x, w, stride, col0, out);
}

#[inline(always)]
fn gemv_accumulate_portable(x: &[f32], w: &[f32], stride: usize, col0: usize, out: &mut [f32]) {
    let m = out.len();
    let k = x.len();
    let k4 = k - k % 4;
    let row = |r: usize| &w[r * stride + col0..r * stride + col0 + m];
    let mut r = 0;
    while r < k4 {
        let (a0, a1, a2, a3) = (x[r], x[r + 1], x[r + 2], x[r + 3]);
        let (w0, w1, w2, w3) = (row(r), row(r + 1), row(r + 2), row(r + 3));
        for j in 0..m {
            let acc = a0.mul_add(w0[j], out[j]);
            let acc = a1.mul_add(w1[j], acc);
            let acc = a2.mul_add(w2[j], acc);
            out[j] = a3.mul_add(w3[j], acc);
        }
        r += 4;
    }
    for (r, &a) in x.iter().enumerate().skip(k4) {
        for (o, &wv) in out.iter_mut().zip(row(r)) {
            *o = a.mul_add(wv, *o);
        }
    }
}

/// [`gemv_accumulate_portable`] compiled for AVX2 and FMA.
///
/// # Safety
/// The CPU supports AVX2 and FMA (checked with `is_x86_feature_detected!`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gemv_accumulate_avx2(x: &[f32], w: &[f32], stride: usize, col0: usize, out: &mut [f32]) {
    gemv_accumulate_portable(x, w, stride, col0, out)
}

/// [`gemv_accumulate_portable`] compiled for AVX-512.
///
/// # Safety
/// The CPU supports AVX-512F, AVX2 and FMA (checked with `is_x86_feature_detected!`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn gemv_accumulate_avx512(x: &[f32], w: &[f32], stride: usize, col0: usize, out: &mut [f32]) {
    gemv_accumulate_portable(x, w, stride, col0, out)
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
