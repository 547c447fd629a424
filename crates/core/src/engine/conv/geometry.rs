//! Sliding-window geometry shared by Conv and the pools: the window
//! (kernel, strides, dilations, pads, auto_pad, ceil_mode) and the output
//! size / padding of each spatial axis, per the ONNX spec. Parsing the
//! window from a node's attributes stays with the ONNX importer
//! (`onnx::ops::conv::geometry`).

/// ONNX's `auto_pad`: how the pads of a window are found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AutoPad {
    /// The explicit `pads` (`Window::pads`).
    NotSet,
    /// Output size `ceil(input / stride)`, the odd pad at the end.
    SameUpper,
    /// Output size `ceil(input / stride)`, the odd pad at the beginning.
    SameLower,
    /// No padding.
    Valid,
}

/// The window of a Conv or pool, normalised to two spatial axes: a 1-D op
/// gets a leading axis of size 1 with a kernel of 1 and no padding.
#[derive(Clone, Debug, PartialEq)]
pub struct Window {
    /// The op's own spatial rank (1 or 2).
    pub rank: usize,
    /// Kernel size per normalised axis.
    pub kernel: [usize; 2],
    /// Stride per normalised axis.
    pub stride: [usize; 2],
    /// Dilation per normalised axis.
    pub dilation: [usize; 2],
    /// Explicit pads per axis, `[begin, end]` (used when `auto_pad` is NOTSET).
    pub pads: [[usize; 2]; 2],
    /// How the pads are found.
    pub auto_pad: AutoPad,
    /// Round the output size up (pools only).
    pub ceil_mode: bool,
}

/// One spatial axis resolved for a concrete input size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Axis {
    /// Input size.
    pub input: usize,
    /// Output size.
    pub out: usize,
    /// Kernel size (taps).
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Dilation: the distance between taps.
    pub dilation: usize,
    /// Padding before the first input value.
    pub pad_begin: usize,
    /// Padding after the last input value.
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
    pub(crate) fn valid_outputs(&self, k: usize) -> (usize, usize) {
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

impl Window {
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
