//! Conv with its receptive fields read in place: the dense kernel's rows
//! are output positions, and each row's K values are runs of the input
//! itself (`engine::dense::Gather`), so no patch is ever copied.
//!
//! Every tap of a position is at `start(position) + segment + t`, with `t`
//! below the run length: for an NCHW image the segments are `(c, kernel
//! row)` with runs of `kw` values, for a channels-last one kernel rows with
//! runs of `kw * C` (one value or `C` values per tap when the kernel is
//! dilated across).
//! That is the patch order the weights are packed in (`(c, kh, kw)` and
//! `(kh, kw, c)`). A padded conv reads a zero-padded copy of each image,
//! one write of the input instead of one per tap.

use std::mem::MaybeUninit;
use std::ops::Range;

use super::geometry::Axis;
use super::layout::{panel_width, Order};
use crate::engine::dense::{Gather, Input, Output, PackedDense};

/// Where a conv's positions and taps are in one (padded) image.
#[derive(Debug)]
pub(super) struct InPlace {
    /// Per output position (row-major), where its receptive field starts.
    starts: Vec<usize>,
    /// Per run of the receptive field (in K order), its offset from the start.
    segments: Vec<usize>,
    run: usize,
    /// The padded image's `(height, width)` when the conv pads, else `None`.
    padded: Option<(usize, usize)>,
    image: usize,
    /// What it was built for.
    key: (Order, usize, Axis, Axis),
}

impl InPlace {
    pub fn new(order: Order, cg: usize, (ah, aw): (&Axis, &Axis)) -> InPlace {
        let pads = ah.pad_begin + ah.pad_end + aw.pad_begin + aw.pad_end;
        let (hp, wp) = (
            ah.input + ah.pad_begin + ah.pad_end,
            aw.input + aw.pad_begin + aw.pad_end,
        );
        let (kh, kw, dh, dw) = (ah.kernel, aw.kernel, ah.dilation, aw.dilation);
        // A position's step along a row of the image, and its channel step.
        let (unit, channel) = match order {
            Order::Nchw => (1, hp * wp),
            Order::Nhwc => (cg, 1),
        };
        let mut starts = Vec::with_capacity(ah.out * aw.out);
        for oy in 0..ah.out {
            for ox in 0..aw.out {
                starts.push((oy * ah.stride * wp + ox * aw.stride) * unit);
            }
        }
        let tap = |ky: usize, kx: usize| (ky * dh * wp + kx * dw) * unit;
        let (segments, run) = match (order, dw) {
            (Order::Nchw, 1) => (
                (0..cg)
                    .flat_map(|c| (0..kh).map(move |ky| c * channel + tap(ky, 0)))
                    .collect(),
                kw,
            ),
            (Order::Nchw, _) => (
                (0..cg)
                    .flat_map(|c| {
                        (0..kh).flat_map(move |ky| (0..kw).map(move |kx| c * channel + tap(ky, kx)))
                    })
                    .collect(),
                1,
            ),
            (Order::Nhwc, 1) => ((0..kh).map(|ky| tap(ky, 0)).collect(), kw * cg),
            (Order::Nhwc, _) => (
                (0..kh)
                    .flat_map(|ky| (0..kw).map(move |kx| tap(ky, kx)))
                    .collect(),
                cg,
            ),
        };
        InPlace {
            starts,
            segments,
            run,
            padded: (pads > 0).then_some((hp, wp)),
            image: cg * ah.input * aw.input,
            key: (order, cg, *ah, *aw),
        }
    }

    /// Whether this is the geometry of `order`, `cg` and the axes.
    pub fn is_for(&self, order: Order, cg: usize, (ah, aw): (&Axis, &Axis)) -> bool {
        self.key == (order, cg, *ah, *aw)
    }

    /// Convolve `n` images of `x` (laid out as `order`) into `out`, `[n *
    /// oh * ow, width]`, for the output channels of panels `ps`: every float
    /// of it written, so it may start uninitialised. `scratch` holds the
    /// padded image when the conv pads.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        dense: &PackedDense,
        x: &[f32],
        (order, cg): (Order, usize),
        n: usize,
        (ah, aw): (&Axis, &Axis),
        out: &mut [MaybeUninit<f32>],
        scratch: &mut Vec<f32>,
        ps: Range<usize>,
    ) {
        let width = panel_width(dense.m(), &ps);
        let p = self.starts.len();
        assert!(x.len() >= n * self.image, "conv input too short");
        assert!(out.len() >= n * p * width, "conv output buffer too short");
        if let Some((hp, wp)) = self.padded {
            // The padding cells are never written: zeroed once, the same
            // cells for every image.
            scratch.clear();
            scratch.resize(cg * hp * wp, 0.0);
        }
        for img in 0..n {
            let image = &x[img * self.image..][..self.image];
            let src = match self.padded {
                Some((hp, wp)) => {
                    copy_padded(image, order, cg, (ah, aw), (hp, wp), scratch);
                    &scratch[..]
                }
                None => image,
            };
            let gather = Gather {
                x: src,
                starts: &self.starts,
                segments: &self.segments,
                run: self.run,
            };
            dense.run(
                Input::gathered(gather),
                Output::uninit(&mut out[img * p * width..][..p * width], width).panels(ps.clone()),
            );
        }
    }
}

/// `image` into the interior of the zero-padded `[cg, hp, wp]` (NCHW) or
/// `[hp, wp, cg]` (channels-last) `padded`.
fn copy_padded(
    image: &[f32],
    order: Order,
    cg: usize,
    (ah, aw): (&Axis, &Axis),
    (hp, wp): (usize, usize),
    padded: &mut [f32],
) {
    let (h, w) = (ah.input, aw.input);
    match order {
        Order::Nchw => {
            for (i, line) in image.chunks_exact(w).enumerate() {
                let (c, r) = (i / h, i % h);
                let at = (c * hp + r + ah.pad_begin) * wp + aw.pad_begin;
                padded[at..at + w].copy_from_slice(line);
            }
        }
        Order::Nhwc => {
            for (r, line) in image.chunks_exact(w * cg).enumerate() {
                let at = ((r + ah.pad_begin) * wp + aw.pad_begin) * cg;
                padded[at..at + w * cg].copy_from_slice(line);
            }
        }
    }
}
