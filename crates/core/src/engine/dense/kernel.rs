//! The AVX-512 register tile of [`super::PackedDense`]: up to 6 rows x 4
//! panels (or 12 x 2, 8 x 3) of output accumulated over a block of K, the
//! left operand's values broadcast from wherever its rows start.

use super::LANES;

/// Rows of a 4-panel tile: 24 accumulators.
pub(super) const TILE_ROWS: usize = 6;
pub(super) const TILE_PANELS: usize = 4;

/// Rows per tile for a tile of `panels` panels: about 24 accumulators, so
/// that narrow layers (a conv with 16 or 32 output channels, a Q head) still
/// keep both FMA ports busy past their latency.
pub(super) fn tile_rows(panels: usize) -> usize {
    match panels {
        1 | 2 => 12,
        3 => 8,
        _ => TILE_ROWS,
    }
}

/// The K block of one pass: all of K unless the call has enough row tiles
/// to reuse a block and K is long enough to spill a tile's weights out of
/// L1 (`LEGIBLE_KC` overrides, for measurements).
pub(super) fn k_block(k: usize, rows: usize) -> usize {
    static KC: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let kc = *KC.get_or_init(|| {
        std::env::var("LEGIBLE_KC")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(128)
    });
    if kc == 0 || rows <= TILE_ROWS * 2 || k <= kc * 3 / 2 {
        k
    } else {
        kc
    }
}

/// One column tile: up to 4 panels starting at `w`.
pub(super) struct Tile<'a> {
    /// The K block of this pass as `(offset from a row's start, length)`
    /// runs: one for strided rows, one per contiguous run for gathered ones.
    pub pieces: &'a [(usize, usize)],
    /// Floats from one panel to the next.
    pub panel: usize,
    /// The weights of the block's first K step, first panel.
    pub w: *const f32,
    pub bias: *const f32,
    /// Valid output columns in this tile (the panels are zero-padded).
    pub cols: usize,
    /// Add to what `out` holds (a later K block) instead of to the bias.
    pub accumulate: bool,
    pub relu: bool,
}

/// Where a tile's rows start.
#[derive(Clone, Copy)]
pub(super) enum TileRows<'a> {
    /// Row `r` at `x + r * stride`: the common case, addressed in registers.
    Strided(*const f32, usize),
    /// Row `r` at `starts[r]`.
    Starts(&'a [*const f32]),
}

/// `r` rows x `p` panels of output into `out` (row stride `os`).
///
/// # Safety
/// The CPU has AVX-512F; every row start plus every piece is in bounds, as
/// are `t.w` over the block and `out` over `r` rows of `t.cols` columns.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn tile_dispatch(r: usize, p: usize, t: &Tile, rows: TileRows, out: *mut f32, os: usize) {
    // SAFETY: the caller upholds this function's contract (above), which is the one `tile` needs.
    unsafe {
        macro_rules! go {
        ($($r:literal, $p:literal);*) => {
            match (r, p) {
                $(($r, $p) => tile::<$r, $p>(t, rows, out, os),)*
                _ => unreachable!("tile sizes are bounded by tile_rows and TILE_PANELS"),
            }
        };
    }
        go!(1,1; 1,2; 1,3; 1,4; 2,1; 2,2; 2,3; 2,4; 3,1; 3,2; 3,3; 3,4;
        4,1; 4,2; 4,3; 4,4; 5,1; 5,2; 5,3; 5,4; 6,1; 6,2; 6,3; 6,4;
        7,1; 7,2; 7,3; 8,1; 8,2; 8,3; 9,1; 9,2; 10,1; 10,2; 11,1; 11,2; 12,1; 12,2)
    }
}

/// `R` rows x `P` panels of output, accumulated in registers over the
/// block's pieces. A strided call has one piece; a convolution read in place
/// one per contiguous run of its receptive field, which costs about as
/// little (runs of 8 floats: 79 against 83 G multiply-adds/s from L1).
///
/// # Safety
/// As for [`tile_dispatch`].
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn tile<const R: usize, const P: usize>(t: &Tile, rows: TileRows, out: *mut f32, os: usize) {
    // SAFETY: the caller upholds `tile_dispatch`'s contract: the CPU has AVX-512F and every row the pieces address is in bounds.
    unsafe {
        match rows {
            TileRows::Strided(x, stride) => tile_over::<R, P>(t, |r| x.add(r * stride), out, os),
            TileRows::Starts(starts) => tile_over::<R, P>(t, |r| starts[r], out, os),
        }
    }
}

/// `R` rows x `P` panels of output, over rows addressed by `row`.
///
/// # Safety
/// As for [`tile_dispatch`], with `row(r)` the start of row `r`.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn tile_over<const R: usize, const P: usize>(
    t: &Tile,
    row: impl Fn(usize) -> *const f32,
    out: *mut f32,
    os: usize,
) {
    // SAFETY: the caller upholds `tile_dispatch`'s contract: the CPU has AVX-512F, `row(r) + piece` and `t.w` stay inside their buffers over the block, and `out` holds `R` rows of `t.cols` columns at stride `os`.
    unsafe {
        use std::arch::x86_64::*;
        let mut acc = [[_mm512_setzero_ps(); P]; R];
        if t.accumulate {
            for (r, row) in acc.iter_mut().enumerate() {
                for (p, v) in row.iter_mut().enumerate() {
                    let c0 = p * LANES;
                    let src = out.add(r * os + c0);
                    let n = t.cols - c0;
                    *v = if n >= LANES {
                        _mm512_loadu_ps(src)
                    } else {
                        _mm512_maskz_loadu_ps(((1u32 << n) - 1) as u16, src)
                    };
                }
            }
        } else {
            for p in 0..P {
                let b = _mm512_loadu_ps(t.bias.add(p * LANES));
                for row in acc.iter_mut() {
                    row[p] = b;
                }
            }
        }
        let panel = t.panel;
        let mut w = t.w;
        for &(offset, len) in t.pieces {
            let x: [*const f32; R] = std::array::from_fn(|r| row(r).add(offset));
            for kk in 0..len {
                let mut wv = [_mm512_setzero_ps(); P];
                for (p, wp) in wv.iter_mut().enumerate() {
                    *wp = _mm512_loadu_ps(w.add(p * panel + kk * LANES));
                }
                for (r, row) in acc.iter_mut().enumerate() {
                    let xv = _mm512_set1_ps(*x[r].add(kk));
                    for p in 0..P {
                        row[p] = _mm512_fmadd_ps(xv, wv[p], row[p]);
                    }
                }
            }
            w = w.add(len * LANES);
        }
        let zero = _mm512_setzero_ps();
        for (r, row) in acc.iter().enumerate() {
            for (p, &v) in row.iter().enumerate() {
                let v = if t.relu { _mm512_max_ps(v, zero) } else { v };
                let c0 = p * LANES;
                let dst = out.add(r * os + c0);
                let n = t.cols - c0;
                if n >= LANES {
                    _mm512_storeu_ps(dst, v);
                } else {
                    _mm512_mask_storeu_ps(dst, ((1u32 << n) - 1) as u16, v);
                }
            }
        }
    }
}
