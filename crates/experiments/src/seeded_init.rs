//! Seeded initialisation of trainable variables.
//!
//! candle's CPU random number generator cannot be seeded
//! (`Device::set_seed` fails on the CPU), so a `VarBuilder::from_varmap`
//! network starts from different weights in every process and a training
//! run's `--seed` would not reproduce it. This backend draws each new
//! variable from the caller's seeded generator instead, with the
//! distribution candle-nn asks for (`Init`: constant, normal, uniform,
//! Kaiming), and stores it in the `VarMap` as `VarMap::get` would. The
//! draws follow the order in which the model asks for its variables, which
//! a model's `new` fixes.

use std::sync::Mutex;

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::{Init, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// A `VarBuilder` whose new variables go into `varmap`, drawn from a
/// generator seeded with `seed`.
pub fn seeded_var_builder(varmap: &VarMap, seed: u64, dtype: DType, dev: &Device) -> VarBuilder<'static> {
    let backend = SeededInit {
        varmap: varmap.clone(),
        rng: Mutex::new(StdRng::seed_from_u64(seed)),
    };
    VarBuilder::from_backend(Box::new(backend), dtype, dev.clone())
}

struct SeededInit {
    varmap: VarMap,
    rng: Mutex<StdRng>,
}

impl SeededInit {
    fn draw(&self, shape: &Shape, init: Init) -> Vec<f64> {
        let n = shape.elem_count();
        let mut rng = self.rng.lock().unwrap_or_else(|e| e.into_inner());
        let mut normal = |mean: f64, std: f64| -> Vec<f64> {
            (0..n).map(|_| mean + std * standard_normal(&mut rng)).collect()
        };
        match init {
            Init::Const(v) => vec![v; n],
            Init::Randn { mean, stdev } => normal(mean, stdev),
            Init::Uniform { lo, up } => uniform(&mut rng, n, lo, up),
            Init::Kaiming {
                dist,
                fan,
                non_linearity,
            } => {
                let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
                match dist {
                    NormalOrUniform::Normal => normal(0.0, std),
                    NormalOrUniform::Uniform => {
                        let bound = 3f64.sqrt() * std;
                        uniform(&mut rng, n, -bound, bound)
                    }
                }
            }
        }
    }
}

fn uniform(rng: &mut StdRng, n: usize, lo: f64, up: f64) -> Vec<f64> {
    (0..n).map(|_| lo + (up - lo) * rng.random::<f64>()).collect()
}

/// Box-Muller (one of the pair; simple, and the stream stays easy to follow).
fn standard_normal(rng: &mut StdRng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]: ln is finite
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

impl SimpleBackend for SeededInit {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut vars = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        if let Some(var) = vars.get(name) {
            if var.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let values = Tensor::from_vec(self.draw(&s, h), s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&values)?;
        let tensor = var.as_tensor().clone();
        vars.insert(name.to_string(), var);
        Ok(tensor)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("seeded initialisation creates {name} only with a shape (use `get`)")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .contains_key(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::init::{FanInOut, NonLinearity};

    fn build(seed: u64) -> (VarMap, Vec<f32>, Vec<f32>) {
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, seed, DType::F32, &Device::Cpu);
        let kaiming = Init::Kaiming {
            dist: NormalOrUniform::Normal,
            fan: FanInOut::FanIn,
            non_linearity: NonLinearity::ReLU,
        };
        let w = vb.get_with_hints((64, 400), "w", kaiming).unwrap();
        let b = vb
            .get_with_hints(4000, "b", Init::Uniform { lo: -0.5, up: 0.5 })
            .unwrap();
        let flat = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        (vm, flat(w), flat(b))
    }

    /// Same seed, same values; another seed, others; and the moments are
    /// the ones asked for (Kaiming ReLU fan-in: std sqrt(2 / 400)).
    #[test]
    fn seeded_draws_repeat_and_follow_the_init() {
        let (vm, w, b) = build(3);
        let (_, w2, b2) = build(3);
        let (_, w3, _) = build(4);
        assert_eq!((&w, &b), (&w2, &b2));
        assert_ne!(w, w3);
        assert_eq!(vm.all_vars().len(), 2);
        let mean = w.iter().map(|&v| v as f64).sum::<f64>() / w.len() as f64;
        let std = (w.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / w.len() as f64).sqrt();
        let want = (2.0f64 / 400.0).sqrt();
        assert!(
            mean.abs() < 0.01 && (std / want - 1.0).abs() < 0.05,
            "mean {mean} std {std}"
        );
        assert!(b.iter().all(|&v| (-0.5..0.5).contains(&v)));
        let b_mean = b.iter().map(|&v| v as f64).sum::<f64>() / b.len() as f64;
        assert!(b_mean.abs() < 0.03, "{b_mean}");
    }
}
