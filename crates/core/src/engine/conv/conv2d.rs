//! [`HostConv2d`]: the Conv host kernel ([`HostConv`]) behind candle-nn's
//! `Conv2dConfig`, what the safetensors convolutional architectures'
//! frozen layers (`legible_nets::models::layers`) run.

use crate::kernel_bail;
use candle_core::{DType, Device, Tensor};

use super::geometry::{AutoPad, Window};
use super::host::HostConv;
use crate::activation::Activation;
use crate::engine::host::{is_cpu_f32, to_f32_vec};

/// A 2-D convolution with constant f32 weights, run by the Conv kernel's
/// host path (chunked im2col and one gemm per chunk, bias and activation
/// fused): what the safetensors convolutional architectures
/// (`legible_nets::models`) run at inference instead of candle's `conv2d`.
#[derive(Debug)]
pub struct HostConv2d(HostConv);

impl HostConv2d {
    /// `weight` `[M, C/groups, kh, kw]`, `bias` `[M]`; symmetric `padding`,
    /// the same `stride` and `dilation` on both axes (candle's
    /// `Conv2dConfig`), and an optional activation applied in place.
    pub fn new(
        weight: &Tensor,
        bias: Option<&Tensor>,
        cfg: &candle_nn::Conv2dConfig,
        act: Option<Activation>,
    ) -> candle_core::Result<HostConv2d> {
        let (m, cg, kh, kw) = weight.dims4()?;
        let weight = weight.to_dtype(DType::F32)?.to_device(&Device::Cpu)?;
        let host_weight = to_f32_vec(&weight)?;
        let host_bias = match bias {
            Some(b) => {
                let b = b.to_dtype(DType::F32)?.to_device(&Device::Cpu)?.flatten_all()?;
                if b.elem_count() != m {
                    kernel_bail!("bias {:?} for {m} output channels", b.dims());
                }
                Some(to_f32_vec(&b)?)
            }
            None => None,
        };
        let p = cfg.padding;
        let window = Window {
            rank: 2,
            kernel: [kh, kw],
            stride: [cfg.stride; 2],
            dilation: [cfg.dilation; 2],
            pads: [[p, p], [p, p]],
            auto_pad: AutoPad::NotSet,
            ceil_mode: false,
        };
        Ok(HostConv2d(HostConv::new(
            window,
            cfg.groups,
            (m, cg),
            host_weight,
            host_bias,
            act,
        )))
    }

    /// Return outputs as channels-last views (NHWC memory, NCHW shape), for
    /// a next layer that is a convolution too: it reads them without a copy
    /// (see `rows.rs`). Grouped convolutions keep NCHW.
    pub fn with_channels_last_output(mut self) -> HostConv2d {
        self.0.set_channels_last_output(true);
        self
    }

    /// `x` `[N, C, H, W]` f32 on the CPU (any layout) to `[N, M, OH, OW]`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if x.rank() != 4 || !is_cpu_f32(x) {
            kernel_bail!(
                "HostConv2d takes a 4-D f32 CPU tensor, got {:?} {:?} on {:?}",
                x.dtype(),
                x.dims(),
                x.device()
            );
        }
        self.0.run(x)
    }
}
