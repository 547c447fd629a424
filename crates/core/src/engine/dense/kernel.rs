//! The register tile of [`super::PackedDense`], written once over
//! [`Simd`]: up to `R` rows x `P` panels of output accumulated over a block
//! of K, the left operand's values broadcast from wherever its rows start.
//! Tile shapes follow the register file: about 24 accumulators with
//! AVX-512's 32 zmm (6 x 4 panels, 8 x 3, 12 x 2, 12 x 1) and NEON's 32 q
//! registers (6 x 1 panel: 24 vectors of 4), 12 with AVX2's 16 ymm (6 rows
//! x 1 panel = 2 vectors per row) and for the portable level (3 x 1).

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
    } else if p > MAX_PANELS {
        MAX_PANELS
    } else {
        p
    }
}

/// Rows per tile of `panels` panels at this level: the accumulator budget
/// (at most 12), so that narrow layers (a conv with 16 or 32 output
/// channels, a Q head) still keep both FMA ports busy past their latency.
#[inline(always)]
pub(super) const fn tile_rows<S: Simd>(panels: usize) -> usize {
    let r = S::TILE_ACCUMULATORS / (panels * vectors_per_panel::<S>());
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
const MAX_PANELS: usize = 4;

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

/// `r` rows x `p` panels of output into `out` (row stride `os`), with
/// `r <= tile_rows::<S>(p)` and `p <= tile_panels::<S>()`.
///
/// # Safety
/// Every row start plus every piece is in bounds, as are `t.w` over the
/// block and `out` over `r` rows of `t.cols` columns.
#[inline(always)]
pub(super) unsafe fn tile_dispatch<S: Simd>(
    s: S,
    r: usize,
    p: usize,
    t: &Tile,
    rows: TileRows,
    out: *mut f32,
    os: usize,
) {
    // Each shape in a function of its own; `TileCall` relies on this
    // function's contract (above), which is the one `tile` needs.
    macro_rules! go {
        ($($r:literal, $p:literal);*) => {
            match (r, p) {
                $(($r, $p) => s.compiled(TileCall::<$r, $p> { t, rows, out, os }),)*
                _ => unreachable!("tile sizes are bounded by tile_rows and tile_panels"),
            }
        };
    }
    go!(1,1; 1,2; 1,3; 1,4; 2,1; 2,2; 2,3; 2,4; 3,1; 3,2; 3,3; 3,4;
        4,1; 4,2; 4,3; 4,4; 5,1; 5,2; 5,3; 5,4; 6,1; 6,2; 6,3; 6,4;
        7,1; 7,2; 7,3; 8,1; 8,2; 8,3; 9,1; 9,2; 10,1; 10,2; 11,1; 11,2; 12,1; 12,2)
}

/// One tile shape's call, run by [`Simd::compiled`] as a function of its
/// own: `tile_dispatch`'s arguments, whose contract its caller upholds.
struct TileCall<'a, const R: usize, const P: usize> {
    t: &'a Tile<'a>,
    rows: TileRows<'a>,
    out: *mut f32,
    os: usize,
}

impl<const R: usize, const P: usize> WithSimd for TileCall<'_, R, P> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        // SAFETY: only `tile_dispatch` builds a `TileCall`, from arguments
        // its own contract (the one `tile` needs) covers.
        unsafe { tile::<S, R, P>(s, self.t, self.rows, self.out, self.os) }
    }
}

/// `R` rows x `P` panels of output, accumulated in registers over the
/// block's pieces. A strided call has one piece; a convolution read in place
/// one per contiguous run of its receptive field, which costs about as
/// little (runs of 8 floats: 79 against 83 G multiply-adds/s from L1 with
/// AVX-512).
///
/// # Safety
/// As for [`tile_dispatch`].
#[inline(always)]
unsafe fn tile<S: Simd, const R: usize, const P: usize>(
    s: S,
    t: &Tile,
    rows: TileRows,
    out: *mut f32,
    os: usize,
) {
    // Shapes this level never asks for: compiled to nothing.
    if P > tile_panels::<S>() || R > tile_rows::<S>(P) {
        unreachable!("tile sizes are bounded by tile_rows and tile_panels");
    }
    // SAFETY: the caller upholds `tile_dispatch`'s contract: every row the pieces address is in bounds.
    unsafe {
        match rows {
            TileRows::Strided(x, stride) => tile_over::<S, R, P>(s, t, Strided(x, stride), out, os),
            TileRows::Starts(starts) => tile_over::<S, R, P>(s, t, Starts(starts), out, os),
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

/// `R` rows x `P` panels of output, over rows addressed by `row`.
///
/// # Safety
/// As for [`tile_dispatch`], with `rows.row(r)` the start of row `r`.
#[inline(always)]
unsafe fn tile_over<S: Simd, const R: usize, const P: usize>(
    s: S,
    t: &Tile,
    rows: impl RowStart,
    out: *mut f32,
    os: usize,
) {
    // SAFETY: the caller upholds `tile_dispatch`'s contract: `row(r) + piece` and `t.w` stay inside their buffers over the block, and `out` holds `R` rows of `t.cols` columns at stride `os` (panels past `t.cols` are cut to it).
    unsafe {
        let mut acc = [[s.panel_zero(); P]; R];
        if t.accumulate {
            for (r, row) in acc.iter_mut().enumerate() {
                for (p, v) in row.iter_mut().enumerate() {
                    let c0 = p * LANES;
                    *v = s.panel_load_first(out.add(r * os + c0), t.cols - c0);
                }
            }
        } else {
            for p in 0..P {
                let b = s.panel_load(t.bias.add(p * LANES));
                for row in acc.iter_mut() {
                    row[p] = b;
                }
            }
        }
        let panel = t.panel;
        let mut w = t.w;
        for &(offset, len) in t.pieces {
            let mut x = [std::ptr::null::<f32>(); R];
            for (r, x) in x.iter_mut().enumerate() {
                *x = rows.row(r).add(offset);
            }
            for kk in 0..len {
                let mut wv = [s.panel_zero(); P];
                for (p, wp) in wv.iter_mut().enumerate() {
                    *wp = s.panel_load(w.add(p * panel + kk * LANES));
                }
                for (r, row) in acc.iter_mut().enumerate() {
                    let xv = s.splat(*x[r].add(kk));
                    for p in 0..P {
                        row[p] = s.panel_fma(xv, wv[p], row[p]);
                    }
                }
            }
            w = w.add(len * LANES);
        }
        for (r, row) in acc.iter().enumerate() {
            for (p, &v) in row.iter().enumerate() {
                let v = if t.relu { s.panel_relu(v) } else { v };
                let c0 = p * LANES;
                s.panel_store_first(out.add(r * os + c0), v, t.cols - c0);
            }
        }
    }
}
