//! Activations that kernels apply in their epilogue (Gemm+Relu, Conv+Relu):
//! the `Activation` enum is the fusion currency between the ONNX planner and
//! the host kernels, and a candle op on other devices.

use candle_core::Tensor;

/// An elementwise activation a dense or conv kernel fuses after its
/// matrix product, on any tensor ([`Activation::apply`]) or in place on
/// host f32 values ([`Activation::apply_slice`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Activation {
    /// `max(x, 0)`.
    Relu,
    /// `x` for `x >= 0`, `alpha * x` below (the field is `alpha`).
    LeakyRelu(f32),
    /// `1 / (1 + e^-x)`.
    Sigmoid,
    /// The hyperbolic tangent.
    Tanh,
    /// Clip with constant bounds (ReLU6 is `Clip(0, 6)`).
    Clip(f32, f32),
}

impl Activation {
    /// Apply it with candle ops (any device, any dtype candle supports);
    /// candle's error when an op fails.
    pub fn apply(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match *self {
            Activation::Relu => x.relu(),
            Activation::LeakyRelu(alpha) => {
                // max(x, 0) + alpha * min(x, 0)
                let pos = x.relu()?;
                let neg = x.minimum(0f64)?;
                pos + (neg * alpha as f64)?
            }
            Activation::Sigmoid => candle_nn::ops::sigmoid(x),
            Activation::Tanh => x.tanh(),
            Activation::Clip(lo, hi) => x.clamp(lo, hi),
        }
    }

    /// The same, in place on host memory: used by fused CPU kernels.
    pub fn apply_slice(&self, xs: &mut [f32]) {
        match *self {
            // `x < 0`, not `f32::max`: NaN stays NaN (IEEE, onnxruntime).
            // A select, not a branch, so that it vectorises.
            Activation::Relu => xs.iter_mut().for_each(|x| *x = if *x < 0.0 { 0.0 } else { *x }),
            Activation::LeakyRelu(a) => xs.iter_mut().for_each(|x| {
                if *x < 0.0 {
                    *x *= a
                }
            }),
            Activation::Sigmoid => xs.iter_mut().for_each(|x| *x = 1.0 / (1.0 + (-*x).exp())),
            Activation::Tanh => xs.iter_mut().for_each(|x| *x = x.tanh()),
            Activation::Clip(lo, hi) => xs.iter_mut().for_each(|x| *x = x.clamp(lo, hi)),
        }
    }

    /// The ONNX op type it came from (`Relu`, `Clip`), without parameters:
    /// what plan labels show (`Relu`, the suffix of `Conv(...)+Relu`).
    pub fn name(&self) -> &'static str {
        match self {
            Activation::Relu => "Relu",
            Activation::LeakyRelu(_) => "LeakyRelu",
            Activation::Sigmoid => "Sigmoid",
            Activation::Tanh => "Tanh",
            Activation::Clip(..) => "Clip",
        }
    }
}
