//! Activations that kernels apply in their epilogue (Gemm+Relu, Conv+Relu):
//! the `Activation` enum is the fusion currency between the ONNX planner and
//! the host kernels, and a candle op on other devices.

use candle_core::Tensor;

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Activation {
    Relu,
    LeakyRelu(f32),
    Sigmoid,
    Tanh,
    /// Clip with constant bounds (ReLU6 is `Clip(0, 6)`).
    Clip(f32, f32),
}

impl Activation {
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
            Activation::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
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
