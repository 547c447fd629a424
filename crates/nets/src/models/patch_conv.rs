//! A differentiable 2-D convolution for training: channels-last patches
//! gathered by one `index_select` and multiplied by one `matmul`.
//!
//! candle's CPU `conv2d` backward runs its direct (tiled) convolution for
//! the kernel gradient and a transposed convolution for the input
//! gradient; with the reductions of the embedding's broadcasts they took
//! about 45% of a `legible train tunnel` step. Here the backward of the
//! gather is an `index_add` and the rest is two matmuls, all of which
//! candle runs fast on the CPU.
//!
//! The layout is channels-last throughout, `[B, H, W, C]` in and
//! `[B, OH, OW, O]` out, so that the gather copies runs of `C` contiguous
//! values and the output of one layer is the next one's input without a
//! transpose. Zero padding costs nothing: a padded cell's index is
//! `u32::MAX`, which `index_select` reads as zero and `index_add` skips.

use candle_core::{Device, Result, Tensor};

/// The geometry of a `kernel x kernel` convolution (dilation 1, one group)
/// over `[in_h, in_w]` images, with the gather indices built once.
#[derive(Debug, Clone)]
pub struct PatchConv {
    kernel: usize,
    in_h: usize,
    in_w: usize,
    out_h: usize,
    out_w: usize,
    /// `[out_h * out_w * kernel * kernel]` positions `row * in_w + col` in
    /// `(oy, ox, ky, kx)` order; `u32::MAX` where the patch reads padding.
    index: Tensor,
}

impl PatchConv {
    pub fn new(
        (in_h, in_w): (usize, usize),
        kernel: usize,
        stride: usize,
        padding: usize,
        dev: &Device,
    ) -> Result<PatchConv> {
        let out = |n: usize| {
            (n + 2 * padding)
                .checked_sub(kernel)
                .filter(|_| stride > 0 && kernel > 0)
                .map(|v| v / stride + 1)
        };
        let (Some(out_h), Some(out_w)) = (out(in_h), out(in_w)) else {
            candle_core::bail!(
                "a {kernel}x{kernel} convolution with stride {stride} and padding {padding} does not fit a {in_h}x{in_w} input"
            );
        };
        if in_h * in_w >= u32::MAX as usize {
            candle_core::bail!("a {in_h}x{in_w} input is too large to index with u32");
        }
        let mut index = Vec::with_capacity(out_h * out_w * kernel * kernel);
        for oy in 0..out_h {
            for ox in 0..out_w {
                for ky in 0..kernel {
                    for kx in 0..kernel {
                        // Padded coordinates, shifted back into the image.
                        let (y, x) = (oy * stride + ky, ox * stride + kx);
                        let inside =
                            (padding..padding + in_h).contains(&y) && (padding..padding + in_w).contains(&x);
                        index.push(if inside {
                            ((y - padding) * in_w + (x - padding)) as u32
                        } else {
                            u32::MAX
                        });
                    }
                }
            }
        }
        let index = Tensor::from_vec(index, out_h * out_w * kernel * kernel, dev)?;
        Ok(PatchConv {
            kernel,
            in_h,
            in_w,
            out_h,
            out_w,
            index,
        })
    }

    /// `(out_h, out_w)`.
    pub fn output_dims(&self) -> (usize, usize) {
        (self.out_h, self.out_w)
    }

    /// The convolution of `x` `[B, H, W, C]` (channels-last) with `weight`
    /// `[O, C, k, k]` (PyTorch's layout) and an optional `bias` `[O]`:
    /// `[B, OH, OW, O]`.
    pub fn forward(&self, x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let (o, wc, kh, kw) = weight.dims4()?;
        if (h, w) != (self.in_h, self.in_w) || wc != c || (kh, kw) != (self.kernel, self.kernel) {
            candle_core::bail!(
                "patch conv for [B, {}, {}, C] inputs and {k}x{k} kernels got input {:?} and weight {:?}",
                self.in_h,
                self.in_w,
                x.dims(),
                weight.dims(),
                k = self.kernel
            );
        }
        let kk = self.kernel * self.kernel;
        let positions = self.out_h * self.out_w;
        // [B, P * k * k, C] -> one patch row `(ky, kx, c)` per output position.
        let patches = x
            .reshape((b, h * w, c))?
            .index_select(&self.index, 1)?
            .reshape((b * positions, kk * c))?;
        // The weight in the same `(ky, kx, c)` order: [k * k * C, O].
        let w = weight.permute((2, 3, 1, 0))?.reshape((kk * c, o))?;
        let mut y = patches.matmul(&w)?;
        if let Some(bias) = bias {
            y = y.broadcast_add(bias)?;
        }
        y.reshape((b, self.out_h, self.out_w, o))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Var};
    use candle_nn::Conv2dConfig;

    use legible_testing::max_abs_diff as max_diff;

    /// Outputs and both gradients match candle's `conv2d` (NCHW), across
    /// strides, paddings and kernels that do and do not tile the input.
    /// (candle's own backward fails on the stride-3 case, a shape mismatch
    /// in its transposed convolution, so that case checks the output only.)
    #[test]
    fn matches_candle_conv2d_and_its_gradients() {
        let dev = Device::Cpu;
        for (h, w, c, o, k, stride, padding, grads) in [
            (12, 20, 5, 7, 3, 2, 1, true),
            (6, 10, 4, 3, 3, 2, 1, true),
            (7, 9, 2, 4, 3, 1, 0, true),
            (8, 8, 3, 2, 5, 2, 2, true),
            (5, 6, 1, 3, 3, 3, 1, false),
        ] {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1., (3, c, h, w), &dev).unwrap()).unwrap();
            let wt = Var::from_tensor(&Tensor::randn(0f32, 1., (o, c, k, k), &dev).unwrap()).unwrap();
            let bias = Var::from_tensor(&Tensor::randn(0f32, 1., o, &dev).unwrap()).unwrap();
            let cfg = Conv2dConfig {
                padding,
                stride,
                ..Default::default()
            };
            let conv = candle_nn::Conv2d::new(wt.as_tensor().clone(), Some(bias.as_tensor().clone()), cfg);
            let want = candle_core::Module::forward(&conv, x.as_tensor()).unwrap();
            let geo = PatchConv::new((h, w), k, stride, padding, &dev).unwrap();
            let got = geo
                .forward(&x.permute((0, 2, 3, 1)).unwrap(), &wt, Some(&bias))
                .unwrap()
                .permute((0, 3, 1, 2))
                .unwrap();
            assert_eq!(got.dims(), want.dims(), "{h}x{w} k{k} s{stride} p{padding}");
            assert!(max_diff(&got, &want) < 1e-4, "output {}", max_diff(&got, &want));
            if !grads {
                continue;
            }
            // The same random weighting of the outputs as the loss.
            let mix = Tensor::randn(0f32, 1., want.dims(), &dev).unwrap();
            let grads_want = (&want * &mix).unwrap().sum_all().unwrap().backward().unwrap();
            let grads_got = (&got * &mix).unwrap().sum_all().unwrap().backward().unwrap();
            for (name, v) in [("input", &x), ("weight", &wt), ("bias", &bias)] {
                let (a, b) = (grads_got.get(v).unwrap(), grads_want.get(v).unwrap());
                assert!(max_diff(a, b) < 1e-3, "{name} gradient {}", max_diff(a, b));
            }
            assert_eq!(got.dtype(), DType::F32);
        }
    }

    #[test]
    fn refuses_a_kernel_larger_than_the_padded_input() {
        let err = PatchConv::new((2, 2), 5, 1, 1, &Device::Cpu).unwrap_err();
        assert!(err.to_string().contains("does not fit a 2x2 input"), "{err}");
    }
}
