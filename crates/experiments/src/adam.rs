//! Adam for CPU training, fused into one pass over each variable.
//!
//! candle-nn's `AdamW` runs about ten tensor ops per variable per step,
//! each allocating its result: 28% of a `legible train tunnel` step on the
//! CPU. This is the same update (candle's formula, weight decay 0, f32
//! arithmetic as candle's f32 tensors do it) in one loop per variable, with
//! the moments kept in plain vectors. On other devices the trainer keeps
//! candle's optimizer.

use candle_core::backprop::GradStore;
use candle_core::{DType, Result, Tensor, Var};

/// Adam's hyperparameters (candle's defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamParams {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamParams {
    fn default() -> Self {
        AdamParams {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

#[derive(Debug)]
struct Moments {
    var: Var,
    m: Vec<f32>,
    v: Vec<f32>,
}

/// Adam over a fixed list of f32 variables, moments kept on the host.
#[derive(Debug)]
pub struct FusedAdam {
    vars: Vec<Moments>,
    params: AdamParams,
    step: i32,
}

impl FusedAdam {
    /// Every variable must be f32 (the tunnel network's are).
    pub fn new(vars: Vec<Var>, params: AdamParams) -> Result<FusedAdam> {
        let vars = vars
            .into_iter()
            .map(|var| {
                if var.dtype() != DType::F32 {
                    candle_core::bail!("fused Adam takes f32 variables, got {:?}", var.dtype());
                }
                let n = var.elem_count();
                Ok(Moments {
                    var,
                    m: vec![0.0; n],
                    v: vec![0.0; n],
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(FusedAdam {
            vars,
            params,
            step: 0,
        })
    }

    /// The learning rate of the next steps.
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// Backpropagate `loss` and update every variable that has a gradient.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// One Adam update of every variable that has a gradient in `grads`.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let p = self.params;
        let (b1, b2) = (p.beta1 as f32, p.beta2 as f32);
        let scale_m = (1.0 / (1.0 - p.beta1.powi(self.step))) as f32;
        let scale_v = (1.0 / (1.0 - p.beta2.powi(self.step))) as f32;
        let (lr, eps) = (p.lr as f32, p.eps as f32);
        for Moments { var, m, v } in &mut self.vars {
            let Some(g) = grads.get(var) else { continue };
            let g = g.flatten_all()?.to_vec1::<f32>()?;
            let mut theta = var.flatten_all()?.to_vec1::<f32>()?;
            for (((t, m), v), &g) in theta.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(&g) {
                *m = *m * b1 + g * (1.0 - b1);
                *v = *v * b2 + g * g * (1.0 - b2);
                *t -= (*m * scale_m) / ((*v * scale_v).sqrt() + eps) * lr;
            }
            var.set(&Tensor::from_vec(theta, var.shape(), var.device())?)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::{AdamW, Optimizer, ParamsAdamW};

    /// A few steps on a quadratic loss give candle's AdamW's weights, to
    /// f32 rounding.
    #[test]
    fn matches_candle_adamw_without_weight_decay() {
        let dev = Device::Cpu;
        let init = Tensor::randn(0f32, 1., (7, 5), &dev).unwrap();
        let bias = Tensor::randn(0f32, 1., 5, &dev).unwrap();
        let target = Tensor::randn(0f32, 1., (3, 5), &dev).unwrap();
        let x = Tensor::randn(0f32, 1., (3, 7), &dev).unwrap();
        let vars = || [Var::from_tensor(&init).unwrap(), Var::from_tensor(&bias).unwrap()];
        let loss = |w: &Var, b: &Var| {
            let y = x.matmul(w).unwrap().broadcast_add(b).unwrap();
            (y - &target).unwrap().sqr().unwrap().sum_all().unwrap()
        };
        let [wa, ba] = vars();
        let [wb, bb] = vars();
        let mut ours = FusedAdam::new(vec![wa.clone(), ba.clone()], AdamParams::default()).unwrap();
        let mut theirs = AdamW::new(
            vec![wb.clone(), bb.clone()],
            ParamsAdamW {
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        for step in 0..20 {
            let lr = 1e-2 / (1.0 + 0.1 * step as f64);
            ours.set_learning_rate(lr);
            theirs.set_learning_rate(lr);
            ours.backward_step(&loss(&wa, &ba)).unwrap();
            theirs.backward_step(&loss(&wb, &bb)).unwrap();
        }
        for (a, b) in [(&wa, &wb), (&ba, &bb)] {
            let d = legible_testing::max_abs_diff(a.as_tensor(), b.as_tensor());
            assert!(d < 1e-5, "weights differ by {d}");
        }
        // And they moved: the loss fell.
        assert!(
            loss(&wa, &ba).to_scalar::<f32>().unwrap()
                < loss(
                    &Var::from_tensor(&init).unwrap(),
                    &Var::from_tensor(&bias).unwrap()
                )
                .to_scalar::<f32>()
                .unwrap()
        );
    }

    #[test]
    fn refuses_other_dtypes() {
        let v = Var::zeros(3, DType::F64, &Device::Cpu).unwrap();
        let err = FusedAdam::new(vec![v], AdamParams::default()).unwrap_err();
        assert!(err.to_string().contains("f32"), "{err}");
    }
}
