//! Layers of the safetensors architectures that have two ways to run.
//!
//! Built by `new(cfg, vb)`, a layer runs candle ops: differentiable, on any
//! device, which is what `legible train` needs. Once [`ConvLayer::freeze`]
//! (or [`DenseStack::freeze`]) has been called, which the policy set's
//! loader does for CPU networks, it runs the engine's host kernels on f32
//! CPU inputs instead: the ONNX Conv kernel's chunked im2col + gemm with
//! bias and ReLU fused (`engine::conv::HostConv2d`), and packed dense
//! layers (`engine::dense::PackedDense`). candle's CPU `conv2d` took 3x the
//! time of the ONNX twin of the same tunnel network.
//!
//! A frozen layer keeps its own copy of the weights: a frozen network must
//! not be trained further (its host copy would not follow), and its host
//! path builds no autograd graph.

use std::sync::OnceLock;

use candle_core::{DType, Module, Tensor};
use candle_nn::{Conv2d, Linear};

use legible_core::engine::conv::HostConv2d;
use legible_core::engine::dense::{Input, Output, PackedDense};
use legible_core::engine::host;
use legible_onnx::ops::activation::Activation;

/// A convolution followed by an optional activation.
#[derive(Debug)]
pub struct ConvLayer {
    conv: Conv2d,
    act: Option<Activation>,
    host: OnceLock<HostConv2d>,
}

impl Clone for ConvLayer {
    /// A clone starts unfrozen: it may be trained.
    fn clone(&self) -> Self {
        ConvLayer::new(self.conv.clone(), self.act)
    }
}

impl ConvLayer {
    pub fn new(conv: Conv2d, act: Option<Activation>) -> ConvLayer {
        ConvLayer {
            conv,
            act,
            host: OnceLock::new(),
        }
    }

    pub fn conv(&self) -> &Conv2d {
        &self.conv
    }

    pub fn activation(&self) -> Option<Activation> {
        self.act
    }

    /// Switch to the host kernel for CPU f32 inputs (weights copied now).
    // Only the tests freeze a lone layer: the networks use `freeze_chain`.
    #[allow(dead_code)]
    pub fn freeze(&self) -> candle_core::Result<()> {
        self.freeze_with(false)
    }

    /// [`ConvLayer::freeze`]; with `channels_last_out` the outputs are
    /// channels-last views, which a next conv layer reads without a copy.
    pub fn freeze_with(&self, channels_last_out: bool) -> candle_core::Result<()> {
        if self.host.get().is_none() {
            let mut hc = HostConv2d::new(self.conv.weight(), self.conv.bias(), self.conv.config(), self.act)?;
            if channels_last_out {
                hc = hc.with_channels_last_output();
            }
            let _ = self.host.set(hc);
        }
        Ok(())
    }

    /// Freeze a chain of conv layers, each but the last handing its output
    /// on channels-last.
    pub fn freeze_chain(layers: &[ConvLayer]) -> candle_core::Result<()> {
        for (i, layer) in layers.iter().enumerate() {
            layer.freeze_with(i + 1 < layers.len())?;
        }
        Ok(())
    }
}

impl Module for ConvLayer {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        if let Some(hc) = self.host.get() {
            if xs.device().is_cpu() && xs.dtype() == DType::F32 {
                return hc.forward(xs);
            }
        }
        let y = self.conv.forward(xs)?;
        match self.act {
            Some(a) => a.apply(&y),
            None => Ok(y),
        }
    }
}

/// Linear layers in sequence, `act` after every one but (unless
/// `act_last`) the last.
#[derive(Debug)]
pub struct DenseStack {
    layers: Vec<Linear>,
    act: Activation,
    act_last: bool,
    host: OnceLock<Vec<PackedDense>>,
}

impl Clone for DenseStack {
    fn clone(&self) -> Self {
        DenseStack::new(self.layers.clone(), self.act, self.act_last)
    }
}

impl DenseStack {
    pub fn new(layers: Vec<Linear>, act: Activation, act_last: bool) -> DenseStack {
        DenseStack {
            layers,
            act,
            act_last,
            host: OnceLock::new(),
        }
    }

    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }

    fn act_after(&self, i: usize) -> Option<Activation> {
        (self.act_last || i + 1 < self.layers.len()).then_some(self.act)
    }

    /// Pack the weights for the host kernel.
    pub fn freeze(&self) -> candle_core::Result<()> {
        if self.host.get().is_some() {
            return Ok(());
        }
        let packed = self
            .layers
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let (m, k) = l.weight().dims2()?;
                // candle's Linear holds [out, in]; the kernel takes x W, W [in, out].
                let w = host::to_f32_vec(&l.weight().t()?.contiguous()?)?;
                let b = l.bias().map(host::to_f32_vec).transpose()?;
                PackedDense::new(w, k, m, b.as_deref(), self.act_after(i)).map_err(candle_core::Error::wrap)
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let _ = self.host.set(packed);
        Ok(())
    }

    fn forward_host(&self, packed: &[PackedDense], xs: &Tensor) -> Option<candle_core::Result<Tensor>> {
        let (rows, _) = xs.dims2().ok()?;
        let xs = xs.contiguous().ok()?;
        let out = host::with_f32(&xs, |x| {
            let (mut cur, mut next) = (Vec::new(), Vec::new());
            for (i, layer) in packed.iter().enumerate() {
                let input = if i == 0 { x } else { cur.as_slice() };
                layer.run(Input::strided(input, layer.k(), rows), Output::vec(&mut next));
                std::mem::swap(&mut cur, &mut next);
            }
            cur
        })?;
        Some(Tensor::from_vec(out, (rows, packed.last()?.m()), xs.device()))
    }
}

impl Module for DenseStack {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        if let Some(packed) = self.host.get() {
            let rows = xs.dims().first().copied().unwrap_or(0);
            let fits = xs.rank() == 2 && packed.first().is_some_and(|l| l.k() == xs.dims()[1]);
            // Every row count: candle's matmul of 2-4 rows against the
            // transposed weight cost ~140 us more than the packed kernel on
            // the tunnel net's 1440 x 200 layer.
            if rows > 0 && fits && xs.device().is_cpu() && xs.dtype() == DType::F32 {
                if let Some(y) = self.forward_host(packed, xs) {
                    return y;
                }
            }
        }
        let mut x = xs.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&x)?;
            if let Some(a) = self.act_after(i) {
                x = a.apply(&x)?;
            }
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::Conv2dConfig;

    // Deterministic values in [-1, 1), and the largest |a - b|.
    use legible_onnx::ops::conv::test_util::random as randn;
    use legible_testing::max_abs_diff as max_diff;

    #[test]
    fn frozen_conv_matches_candle() {
        for (stride, padding, groups) in [(1, 0, 1), (2, 1, 1), (4, 0, 1), (1, 1, 2)] {
            let cfg = Conv2dConfig {
                stride,
                padding,
                groups,
                ..Default::default()
            };
            let w = randn(&[8, 6 / groups, 3, 3], 1);
            let b = randn(&[8], 2);
            let layer = ConvLayer::new(Conv2d::new(w, Some(b), cfg), Some(Activation::Relu));
            let x = randn(&[5, 6, 11, 13], 3);
            let want = layer.forward(&x).unwrap();
            layer.freeze().unwrap();
            let got = layer.forward(&x).unwrap();
            assert!(max_diff(&want, &got) < 1e-5, "stride {stride} padding {padding}");
            // A clone is trainable again: the candle path.
            let again = layer.clone().forward(&x).unwrap();
            assert!(max_diff(&want, &again) < 1e-5);
        }
    }

    #[test]
    fn frozen_dense_matches_candle() {
        let layers = vec![
            Linear::new(randn(&[7, 5], 4), Some(randn(&[7], 5))),
            Linear::new(randn(&[3, 7], 6), None),
        ];
        for act_last in [false, true] {
            for rows in [1, 4, 5, 37] {
                let stack = DenseStack::new(layers.clone(), Activation::Relu, act_last);
                let x = randn(&[rows, 5], rows as u64);
                let want = stack.forward(&x).unwrap();
                stack.freeze().unwrap();
                let got = stack.forward(&x).unwrap();
                assert!(max_diff(&want, &got) < 1e-5, "rows {rows}");
            }
        }
    }
}
