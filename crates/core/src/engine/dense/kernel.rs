//! The register tile of [`super::PackedDense`], written once over
//! [`Simd`]: up to `R` rows x `W` vectors of output accumulated over a block
//! of K, the left operand's values broadcast from wherever its rows start.
//! Tile shapes follow the register file: about 24 accumulators with
//! AVX-512's 32 zmm (6 rows x 4 vectors of 16, 8 x 3, 12 x 2, 12 x 1) and
//! NEON's 32 q registers (6 x 4 vectors of 4: one 16-column panel), 12 with
//! AVX2's 16 ymm (6 x 2 vectors of 8) and for the portable level (3 x 4).
//! A tile's last vectors may fall past the layer's columns: a tile is cut
//! to the vectors that hold any (a Q head of 2 to 8 actions is one ymm,
//! not a zero-padded panel of two), and takes more rows instead.

use super::LANES;
use crate::engine::simd::{Simd, WithSimd};

/// Rows of the widest AVX-512 tile (what `k_block` compares a call with).
pub(super) const TILE_ROWS: usize = 6;

/// Vectors per 16-column panel at this level.
#[inline(always)]
const fn vectors_per_panel<S: Simd>() -> usize {
    LANES / S::LANES
}

/// Panels per tile at this level: as many as leave 6 rows within the
/// accumulator budget (4 with AVX-512, 1 elsewhere).
#[inline(always)]
pub(super) const fn tile_panels<S: Simd>() -> usize {
    let p = S::TILE_ACCUMULATORS / (vectors_per_panel::<S>() * TILE_ROWS);
    if p == 0 {
        1
    } else if p > MAX_VECTORS {
        MAX_VECTORS
    } else {
        p
    }
}

/// The vectors a tile of `panels` panels computes when `cols` of its
/// columns are the layer's: whole vectors up to the last one holding any.
#[inline(always)]
pub(super) const fn tile_vectors<S: Simd>(panels: usize, cols: usize) -> usize {
    let all = panels * vectors_per_panel::<S>();
    let used = cols.div_ceil(S::LANES);
    if used < all {
        used
    } else {
        all
    }
}

/// Rows per tile of `vectors` vectors at this level: the accumulator
/// budget (at most 12), so that narrow layers (a conv with 16 or 32 output
/// channels, a Q head) still keep both FMA ports busy past their latency.
#[inline(always)]
pub(super) const fn tile_rows<S: Simd>(vectors: usize) -> usize {
    let r = S::TILE_ACCUMULATORS / vectors;
    if r == 0 {
        1
    } else if r > MAX_ROWS {
        MAX_ROWS
    } else {
        r
    }
}

/// The largest tile any level uses (what `tile_dispatch` is compiled for).
const MAX_ROWS: usize = 12;
const MAX_VECTORS: usize = 4;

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

/// Rows per block of one K pass, each block met by every column tile
/// before the next: all rows, unless this level's tile is one panel wide
/// and the call has several, when each panel would read every row's K block
/// again (from L2 at batch 256): then 48 rows (a multiple of every tile's
/// rows), whose K block stays in L1 across the panels. With AVX2 that took
/// the CartPole MLP at batch 256 from 72.8 to 68.1 us and a 3136 x 576 x
/// 64 product from 28.6 to 40.4 GMAC/s; AVX-512's four-panel tile reads
/// the rows once for most layers, and blocking measured 1-2% slower there.
/// `LEGIBLE_RB` overrides (0: all rows), for measurements.
pub(super) fn row_block<S: Simd>(rows: usize, panels: usize) -> usize {
    static RB: std::sync::OnceLock<Option<usize>> = std::sync::OnceLock::new();
    let forced = *RB.get_or_init(|| std::env::var("LEGIBLE_RB").ok().and_then(|v| v.parse().ok()));
    match forced {
        Some(0) => rows,
        Some(rb) => rb,
        None if tile_panels::<S>() == 1 && panels > 1 => ROW_BLOCK,
        None => rows,
    }
}

/// The row block of [`row_block`].
const ROW_BLOCK: usize = 48;

/// One column tile: up to `tile_panels` panels starting at `w`.
pub(super) struct Tile<'a> {
    /// The K block of this pass as `(offset from a row's start, length)`
    /// runs: one for strided rows, one per contiguous run for gathered ones.
    pub pieces: &'a [(usize, usize)],
    /// Floats from one panel to the next.
    pub panel: usize,
    /// The weights of the block's first K step, first panel.
    pub w: *const f32,
    /// The tile's bias, zero-padded to whole panels.
    pub bias: *const f32,
    /// Valid output columns in this tile (the panels are zero-padded).
    pub cols: usize,
    /// Add to what `out` holds (a later K block) instead of to the bias.
    pub accumulate: bool,
    /// ReLU the result (NaN kept).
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

/// `r` rows x `v` vectors of output into `out` (row stride `os`), with
/// `v <= tile_vectors::<S>(tile_panels::<S>(), t.cols)` and
/// `r <= tile_rows::<S>(v)`.
///
/// # Safety
/// Every row start plus every piece is in bounds, as are `t.w` over the
/// block and `out` over `r` rows of `t.cols` columns.
#[inline(always)]
pub(super) unsafe fn tile_dispatch<S: Simd>(
    s: S,
    r: usize,
    v: usize,
    t: &Tile,
    rows: TileRows,
    out: *mut f32,
    os: usize,
) {
    // Each shape in a function of its own; `TileCall` relies on this
    // function's contract (above), which is the one `tile` needs.
    macro_rules! go {
        ($($r:literal, $v:literal);*) => {
            match (r, v) {
                $(($r, $v) => s.compiled(TileCall::<$r, $v> { t, rows, out, os }),)*
                _ => unreachable!("tile sizes are bounded by tile_rows and tile_vectors"),
            }
        };
    }
    go!(1,1; 1,2; 1,3; 1,4; 2,1; 2,2; 2,3; 2,4; 3,1; 3,2; 3,3; 3,4;
        4,1; 4,2; 4,3; 4,4; 5,1; 5,2; 5,3; 5,4; 6,1; 6,2; 6,3; 6,4;
        7,1; 7,2; 7,3; 8,1; 8,2; 8,3; 9,1; 9,2; 10,1; 10,2; 11,1; 11,2; 12,1; 12,2)
}

/// One tile shape's call, run by [`Simd::compiled`] as a function of its
/// own: `tile_dispatch`'s arguments, whose contract its caller upholds.
struct TileCall<'a, const R: usize, const W: usize> {
    t: &'a Tile<'a>,
    rows: TileRows<'a>,
    out: *mut f32,
    os: usize,
}

impl<const R: usize, const W: usize> WithSimd for TileCall<'_, R, W> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        // SAFETY: only `tile_dispatch` builds a `TileCall`, from arguments
        // its own contract (the one `tile` needs) covers.
        unsafe { tile::<S, R, W>(s, self.t, self.rows, self.out, self.os) }
    }
}

/// `R` rows x `W` vectors of output, accumulated in registers over the
/// block's pieces. A strided call has one piece; a convolution read in place
/// one per contiguous run of its receptive field, which costs about as
/// little (runs of 8 floats: 79 against 83 G multiply-adds/s from L1 with
/// AVX-512).
///
/// # Safety
/// As for [`tile_dispatch`].
#[inline(always)]
unsafe fn tile<S: Simd, const R: usize, const W: usize>(
    s: S,
    t: &Tile,
    rows: TileRows,
    out: *mut f32,
    os: usize,
) {
    // Shapes this level never asks for: compiled to nothing.
    if W > tile_panels::<S>() * vectors_per_panel::<S>() || R > tile_rows::<S>(W) {
        unreachable!("tile sizes are bounded by tile_rows and tile_vectors");
    }
    // SAFETY: the caller upholds `tile_dispatch`'s contract: every row the pieces address is in bounds.
    unsafe {
        match rows {
            TileRows::Strided(x, stride) => tile_over::<S, R, W>(s, t, Strided(x, stride), out, os),
            TileRows::Starts(starts) => tile_over::<S, R, W>(s, t, Starts(starts), out, os),
        }
    }
}

/// Where row `r` of a tile starts: a trait rather than a closure, since a
/// closure would be compiled on its own, without the level's features.
trait RowStart: Copy {
    /// The start of row `r`.
    fn row(self, r: usize) -> *const f32;
}

#[derive(Clone, Copy)]
struct Strided(*const f32, usize);

impl RowStart for Strided {
    #[inline(always)]
    fn row(self, r: usize) -> *const f32 {
        self.0.wrapping_add(r * self.1)
    }
}

#[derive(Clone, Copy)]
struct Starts<'a>(&'a [*const f32]);

impl RowStart for Starts<'_> {
    #[inline(always)]
    fn row(self, r: usize) -> *const f32 {
        self.0[r]
    }
}

/// `R` rows x `W` vectors of output, over rows addressed by `row`.
///
/// # Safety
/// As for [`tile_dispatch`], with `rows.row(r)` the start of row `r`.
#[inline(always)]
unsafe fn tile_over<S: Simd, const R: usize, const W: usize>(
    s: S,
    t: &Tile,
    rows: impl RowStart,
    out: *mut f32,
    os: usize,
) {
    // Vector `c` of the tile is part `c % per` of panel `c / per`: its
    // weights for one step of K are 16 floats apart from the panel's start
    // (`panel` floats from one panel to the next), its columns `c * LANES`
    // on; all constants once the loops over `W` are unrolled.
    let per = vectors_per_panel::<S>();
    let weight = |c: usize| (c / per) * t.panel + (c % per) * S::LANES;
    // SAFETY: the caller upholds `tile_dispatch`'s contract: `row(r) + piece` and `t.w` stay inside their buffers over the block, and `out` holds `R` rows of `t.cols` columns at stride `os` (vectors past `t.cols` are cut to it; `W` vectors reach column `t.cols` at least, and the last holds one of them).
    unsafe {
        let mut acc = [[s.zero(); W]; R];
        if t.accumulate {
            for (r, row) in acc.iter_mut().enumerate() {
                for (c, v) in row.iter_mut().enumerate() {
                    let c0 = c * S::LANES;
                    let p = out.add(r * os + c0);
                    *v = match t.cols - c0 {
                        n if n >= S::LANES => s.load(p),
                        n => s.load_partial(p, n),
                    };
                }
            }
        } else {
            for c in 0..W {
                let b = s.load(t.bias.add(c * S::LANES));
                for row in acc.iter_mut() {
                    row[c] = b;
                }
            }
        }
        let mut w = t.w;
        for &(offset, len) in t.pieces {
            let mut x = [std::ptr::null::<f32>(); R];
            for (r, x) in x.iter_mut().enumerate() {
                *x = rows.row(r).add(offset);
            }
            for kk in 0..len {
                let mut wv = [s.zero(); W];
                for (c, wc) in wv.iter_mut().enumerate() {
                    *wc = s.load(w.add(weight(c) + kk * LANES));
                }
                for (r, row) in acc.iter_mut().enumerate() {
                    let xv = s.splat(*x[r].add(kk));
                    for c in 0..W {
                        row[c] = s.fma(xv, wv[c], row[c]);
                    }
                }
            }
            w = w.add(len * LANES);
        }
        for (r, row) in acc.iter().enumerate() {
            for (c, &v) in row.iter().enumerate() {
                let v = if t.relu { s.relu(v) } else { v };
                let c0 = c * S::LANES;
                let p = out.add(r * os + c0);
                match t.cols - c0 {
                    n if n >= S::LANES => s.store(p, v),
                    n => s.store_partial(p, v, n),
                }
            }
        }
    }
}
