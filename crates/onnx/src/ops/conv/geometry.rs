//! Sliding-window geometry shared by Conv and the pools: attribute parsing
//! (kernel_shape, strides, dilations, pads, auto_pad, ceil_mode) and the
//! output size / padding of each spatial axis, per the ONNX spec.

use super::super::BuildCtx;
use crate::fact::Dim;
use legible_core::error::Result;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum AutoPad {
    NotSet,
    SameUpper,
    SameLower,
    Valid,
}

/// The window of a Conv or pool, normalised to two spatial axes: a 1-D op
/// gets a leading axis of size 1 with a kernel of 1 and no padding.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct Window {
    /// The op's own spatial rank (1 or 2).
    pub rank: usize,
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub dilation: [usize; 2],
    /// Explicit pads per axis, `[begin, end]` (used when `auto_pad` is NOTSET).
    pub pads: [[usize; 2]; 2],
    pub auto_pad: AutoPad,
    pub ceil_mode: bool,
}

/// One spatial axis resolved for a concrete input size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Axis {
    pub input: usize,
    pub out: usize,
    pub kernel: usize,
    pub stride: usize,
    pub dilation: usize,
    pub pad_begin: usize,
    pub pad_end: usize,
}

impl Axis {
    /// The extent of the dilated kernel.
    pub fn extent(&self) -> usize {
        (self.kernel - 1) * self.dilation + 1
    }

    /// Output positions `o` whose tap `k` reads inside the input:
    /// `0 <= o*stride + k*dilation - pad_begin < input`.
    #[inline]
    pub fn valid_outputs(&self, k: usize) -> (usize, usize) {
        let off = (k * self.dilation) as isize - self.pad_begin as isize;
        let s = self.stride as isize;
        let lo = if off >= 0 { 0 } else { (-off + s - 1) / s };
        let room = self.input as isize - off;
        let hi = if room <= 0 {
            0
        } else {
            ((room + s - 1) / s).min(self.out as isize)
        };
        let lo = lo.min(hi);
        (lo as usize, hi as usize)
    }

    /// Kernel taps `k` of output `o` that read inside the input.
    pub fn valid_taps(&self, o: usize) -> (usize, usize) {
        let start = (o * self.stride) as isize - self.pad_begin as isize;
        let d = self.dilation as isize;
        let lo = if start >= 0 { 0 } else { (-start + d - 1) / d };
        let room = self.input as isize - start;
        let hi = if room <= 0 {
            0
        } else {
            ((room + d - 1) / d).min(self.kernel as isize)
        };
        let lo = lo.min(hi);
        (lo as usize, hi as usize)
    }

    /// Kernel taps of output `o` inside the padded input `[-pad_begin,
    /// input + pad_end)` (AveragePool's divisor with count_include_pad: taps
    /// past the end padding, which ceil_mode can create, do not count).
    pub fn taps_in_padded(&self, o: usize) -> usize {
        let start = o * self.stride;
        let limit = self.input + self.pad_begin + self.pad_end;
        if start >= limit {
            return 0;
        }
        (limit - start).div_ceil(self.dilation).min(self.kernel)
    }

    /// How much to pad at the end so that every window lies inside the
    /// padded input (may exceed `pad_end` in ceil mode, may be less than it
    /// when the floor rounding leaves padding unused).
    pub fn needed_end(&self) -> usize {
        ((self.out - 1) * self.stride + self.extent()).saturating_sub(self.input + self.pad_begin)
    }
}

fn positive(ctx: &BuildCtx, name: &str, v: &[i64], rank: usize) -> Result<Vec<usize>> {
    if v.len() != rank {
        return Err(ctx.err(format!(
            "attribute '{name}' has {} values, expected {rank} (one per spatial axis)",
            v.len()
        )));
    }
    v.iter()
        .map(|&x| {
            if x >= 1 {
                Ok(x as usize)
            } else {
                Err(ctx.err(format!("attribute '{name}' must be positive, got {v:?}")))
            }
        })
        .collect()
}

/// Lift per-axis values of a 1-D op to the normalised two axes.
fn two(v: &[usize], fill: usize) -> [usize; 2] {
    match v {
        [a] => [fill, *a],
        [a, b] => [*a, *b],
        _ => [fill, fill],
    }
}

impl Window {
    /// Parse the window attributes of a node with `rank` spatial axes whose
    /// kernel is `kernel` (from `kernel_shape` or the weight's shape).
    /// `ceil_mode` is read only for pools.
    pub fn parse(ctx: &BuildCtx, rank: usize, kernel: &[usize], pool: bool) -> Result<Window> {
        if !(1..=2).contains(&rank) {
            return Err(ctx.err(format!(
                "{rank}-D windows are not supported (only 1-D and 2-D, i.e. inputs of rank 3 or 4)"
            )));
        }
        if kernel.len() != rank || kernel.contains(&0) {
            return Err(ctx.err(format!(
                "kernel shape {kernel:?} is invalid for {rank} spatial axes"
            )));
        }
        let ones = vec![1i64; rank];
        let stride = positive(
            ctx,
            "strides",
            &ctx.attrs.ints("strides")?.unwrap_or_else(|| ones.clone()),
            rank,
        )?;
        let dilation = positive(
            ctx,
            "dilations",
            &ctx.attrs.ints("dilations")?.unwrap_or(ones),
            rank,
        )?;
        let auto_pad = match ctx.attrs.string_or("auto_pad", "NOTSET")?.as_str() {
            "NOTSET" | "" => AutoPad::NotSet,
            "SAME_UPPER" => AutoPad::SameUpper,
            "SAME_LOWER" => AutoPad::SameLower,
            "VALID" => AutoPad::Valid,
            other => {
                return Err(ctx.err(format!(
                    "auto_pad '{other}' is not one of NOTSET, SAME_UPPER, SAME_LOWER, VALID"
                )))
            }
        };
        let mut pads = [[0usize; 2]; 2];
        if auto_pad == AutoPad::NotSet {
            if let Some(p) = ctx.attrs.ints("pads")? {
                if p.len() != 2 * rank {
                    return Err(ctx.err(format!(
                        "attribute 'pads' has {} values, expected {} (begin and end per spatial axis)",
                        p.len(),
                        2 * rank
                    )));
                }
                if p.iter().any(|&x| x < 0) {
                    return Err(ctx.err(format!("negative pads {p:?} are not supported")));
                }
                let off = 2 - rank;
                for i in 0..rank {
                    pads[i + off] = [p[i] as usize, p[i + rank] as usize];
                }
            }
        }
        let ceil_mode = pool && ctx.attrs.int_or("ceil_mode", 0)? != 0;
        Ok(Window {
            rank,
            kernel: two(kernel, 1),
            stride: two(&stride, 1),
            dilation: two(&dilation, 1),
            pads,
            auto_pad,
            ceil_mode,
        })
    }

    /// Resolve one normalised axis (0 or 1) for an input of size `input`.
    pub fn axis(&self, i: usize, input: usize) -> std::result::Result<Axis, String> {
        let (k, s, d) = (self.kernel[i], self.stride[i], self.dilation[i]);
        let extent = (k - 1) * d + 1;
        let (out, pad_begin, pad_end) = match self.auto_pad {
            AutoPad::NotSet => {
                let [pb, pe] = self.pads[i];
                let padded = input + pb + pe;
                if padded < extent {
                    return Err(format!(
                        "spatial size {input} (padded {pb}+{pe}) is smaller than the kernel extent {extent}"
                    ));
                }
                let num = padded - extent;
                let out = if self.ceil_mode {
                    let mut out = num.div_ceil(s) + 1;
                    // The last window must start inside the input or the
                    // begin padding.
                    if (out - 1) * s >= input + pb {
                        out -= 1;
                    }
                    out
                } else {
                    num / s + 1
                };
                (out, pb, pe)
            }
            AutoPad::Valid => {
                if input < extent {
                    return Err(format!(
                        "spatial size {input} is smaller than the kernel extent {extent} (auto_pad VALID)"
                    ));
                }
                ((input - extent) / s + 1, 0, 0)
            }
            AutoPad::SameUpper | AutoPad::SameLower => {
                let out = input.div_ceil(s);
                let total = ((out.max(1) - 1) * s + extent).saturating_sub(input);
                let small = total / 2;
                if self.auto_pad == AutoPad::SameUpper {
                    (out, small, total - small)
                } else {
                    (out, total - small, small)
                }
            }
        };
        if out == 0 {
            return Err(format!("spatial size {input} gives an empty output"));
        }
        Ok(Axis {
            input,
            out,
            kernel: k,
            stride: s,
            dilation: d,
            pad_begin,
            pad_end,
        })
    }

    /// Both normalised axes for an input whose last two dims are `(h, w)`
    /// (`h` is 1 for a 1-D op).
    pub fn axes(&self, h: usize, w: usize) -> std::result::Result<[Axis; 2], String> {
        Ok([self.axis(0, h)?, self.axis(1, w)?])
    }

    /// Output sizes of the op's spatial axes as dimension facts: exact when
    /// the input size is known, `Unknown` otherwise. Errors (kernel larger
    /// than a known input) are reported at plan time.
    pub fn out_dims(&self, spatial: &[Dim]) -> std::result::Result<Vec<Dim>, String> {
        let off = 2 - self.rank;
        spatial
            .iter()
            .enumerate()
            .map(|(i, d)| match d.as_known() {
                Some(n) if n >= 0 => Ok(Dim::known(self.axis(i + off, n as usize)?.out as i64)),
                _ => Ok(Dim::Unknown),
            })
            .collect()
    }

    /// `(pads_begin, pads_end)` are both smaller than the dilated kernel on
    /// every axis, for every input size (SAME pads always are).
    pub fn pads_below_extent(&self) -> bool {
        (0..2).all(|i| {
            let extent = (self.kernel[i] - 1) * self.dilation[i] + 1;
            self.pads[i][0] < extent && self.pads[i][1] < extent
        })
    }

    /// e.g. "3x3 s2 p1" for labels.
    pub fn describe(&self) -> String {
        let off = 2 - self.rank;
        let join = |v: &[usize]| {
            v[off..]
                .iter()
                .map(|x| x.to_string())
                .collect::<Vec<_>>()
                .join("x")
        };
        let mut s = join(&self.kernel);
        if self.stride.iter().any(|&x| x != 1) {
            s += &format!(" s{}", join(&self.stride));
        }
        if self.dilation.iter().any(|&x| x != 1) {
            s += &format!(" d{}", join(&self.dilation));
        }
        match self.auto_pad {
            AutoPad::NotSet if self.pads.iter().flatten().any(|&p| p != 0) => {
                let p: Vec<String> = self.pads[off..].iter().map(|[a, b]| format!("{a}+{b}")).collect();
                s += &format!(" p{}", p.join(","));
            }
            AutoPad::SameUpper => s += " same_upper",
            AutoPad::SameLower => s += " same_lower",
            _ => {}
        }
        s
    }
}
