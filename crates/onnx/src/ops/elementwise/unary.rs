//! Unary math. Each op has a scalar f32 form (the host fast path on
//! contiguous CPU f32 data: one pass, one allocation) and a candle-op form
//! for every other device and dtype.

use candle_core::{DType, Tensor};

use super::{dims, host_tensor, is_float, with_host_f32};
use crate::error::Result;
use crate::fact::{Fact, Known};
use crate::ops::{BuildCtx, Built, Kernel, Registry, RunCtx};

const SELU_ALPHA: f32 = 1.673_263_2;
const SELU_GAMMA: f32 = 1.050_701;
const SQRT_2_OVER_PI: f32 = 0.797_884_6;

#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Un {
    Neg,
    Abs,
    Exp,
    Log,
    Sqrt,
    Reciprocal,
    Floor,
    Ceil,
    /// Half to even.
    Round,
    Sign,
    Erf,
    Softplus,
    Softsign,
    Elu(f32),
    Selu {
        alpha: f32,
        gamma: f32,
    },
    HardSigmoid {
        alpha: f32,
        beta: f32,
    },
    HardSwish,
    Gelu {
        tanh: bool,
    },
    Celu(f32),
    Mish,
    Not,
    Trig(Trig),
}

/// The trigonometric and hyperbolic ops (positional encodings, window
/// functions): f32 on the host path, f64 on the host for every other dtype
/// and device (rare ops, so no candle form), in the input's dtype.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Trig {
    Sin,
    Cos,
    Tan,
    Asin,
    Acos,
    Atan,
    Sinh,
    Cosh,
    Asinh,
    Acosh,
    Atanh,
}

impl Trig {
    const ALL: [(&'static str, Trig); 11] = [
        ("Sin", Trig::Sin),
        ("Cos", Trig::Cos),
        ("Tan", Trig::Tan),
        ("Asin", Trig::Asin),
        ("Acos", Trig::Acos),
        ("Atan", Trig::Atan),
        ("Sinh", Trig::Sinh),
        ("Cosh", Trig::Cosh),
        ("Asinh", Trig::Asinh),
        ("Acosh", Trig::Acosh),
        ("Atanh", Trig::Atanh),
    ];

    fn name(self) -> &'static str {
        Trig::ALL.iter().find(|(_, t)| *t == self).map_or("?", |(n, _)| n)
    }

    fn f32(self, x: f32) -> f32 {
        self.f64(f64::from(x)) as f32
    }

    fn f64(self, x: f64) -> f64 {
        match self {
            Trig::Sin => x.sin(),
            Trig::Cos => x.cos(),
            Trig::Tan => x.tan(),
            Trig::Asin => x.asin(),
            Trig::Acos => x.acos(),
            Trig::Atan => x.atan(),
            Trig::Sinh => x.sinh(),
            Trig::Cosh => x.cosh(),
            Trig::Asinh => x.asinh(),
            Trig::Acosh => x.acosh(),
            Trig::Atanh => x.atanh(),
        }
    }

    /// Any float dtype, any device: through host f64 and back.
    fn tensor(self, x: &Tensor) -> candle_core::Result<Tensor> {
        let v: Vec<f64> = x
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?
            .into_iter()
            .map(|v| self.f64(v))
            .collect();
        Tensor::from_vec(v, x.dims(), x.device())?.to_dtype(x.dtype())
    }
}

fn softplus(x: f32) -> f32 {
    // Stable: max(x, 0) + ln(1 + e^-|x|).
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

fn elu(x: f32, alpha: f32) -> f32 {
    if x > 0.0 {
        x
    } else {
        alpha * x.exp_m1()
    }
}

impl Un {
    /// The op on one f32 value (host path).
    pub(super) fn scalar(self, x: f32) -> f32 {
        match self {
            Un::Neg => -x,
            Un::Abs => x.abs(),
            Un::Exp => x.exp(),
            Un::Log => x.ln(),
            Un::Sqrt => x.sqrt(),
            Un::Reciprocal => 1.0 / x,
            Un::Floor => x.floor(),
            Un::Ceil => x.ceil(),
            Un::Round => x.round_ties_even(),
            Un::Sign => {
                if x > 0.0 {
                    1.0
                } else if x < 0.0 {
                    -1.0
                } else {
                    x
                }
            }
            Un::Erf => candle_core::cpu::erf::erf_f32(x),
            Un::Softplus => softplus(x),
            Un::Softsign => x / (1.0 + x.abs()),
            Un::Elu(a) => elu(x, a),
            Un::Selu { alpha, gamma } => gamma * elu(x, alpha),
            Un::HardSigmoid { alpha, beta } => (alpha * x + beta).clamp(0.0, 1.0),
            Un::HardSwish => x * (x / 6.0 + 0.5).clamp(0.0, 1.0),
            Un::Gelu { tanh: false } => {
                0.5 * x * (1.0 + candle_core::cpu::erf::erf_f32(x * std::f32::consts::FRAC_1_SQRT_2))
            }
            Un::Gelu { tanh: true } => 0.5 * x * (1.0 + (SQRT_2_OVER_PI * (x + 0.044715 * x * x * x)).tanh()),
            Un::Celu(a) => x.max(0.0) + (a * (x / a).exp_m1()).min(0.0),
            Un::Mish => x * softplus(x).tanh(),
            Un::Not => (x == 0.0) as u8 as f32,
            Un::Trig(t) => t.f32(x),
        }
    }

    /// The op from candle ops (any device; F32/F64/F16/BF16, and I64 for
    /// Neg/Abs/Sign, U8 for Not).
    pub(super) fn tensor(self, x: &Tensor) -> candle_core::Result<Tensor> {
        let int = !is_float(x.dtype());
        match self {
            Un::Neg if int => x.zeros_like()?.sub(x),
            Un::Neg => x.neg(),
            Un::Abs => x.abs(),
            Un::Exp => x.exp(),
            Un::Log => x.log(),
            Un::Sqrt => x.sqrt(),
            Un::Reciprocal => x.recip(),
            Un::Floor => x.floor(),
            Un::Ceil => x.ceil(),
            Un::Round => {
                // round() is half away from zero; exact halves go to the
                // even neighbour, 2 * round(x / 2).
                let half = x.sub(&x.floor()?)?.eq(0.5f64)?;
                let even = ((x * 0.5)?.round()? * 2.0)?;
                half.where_cond(&even, &x.round()?)
            }
            Un::Sign => x.sign(),
            Un::Erf => x.erf(),
            Un::Softplus => x.relu()? + x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?,
            Un::Softsign => x.div(&x.abs()?.affine(1.0, 1.0)?),
            Un::Elu(a) => x.elu(a as f64),
            Un::Selu { alpha, gamma } => x.elu(alpha as f64)? * gamma as f64,
            Un::HardSigmoid { alpha, beta } => x.affine(alpha as f64, beta as f64)?.clamp(0f64, 1f64),
            Un::HardSwish => x.mul(&x.affine(1.0 / 6.0, 0.5)?.clamp(0f64, 1f64)?),
            Un::Gelu { tanh: false } => x.gelu_erf(),
            Un::Gelu { tanh: true } => x.gelu(),
            Un::Celu(a) => {
                let neg = ((x / a as f64)?.exp()?.affine(a as f64, -(a as f64)))?.minimum(0f64)?;
                x.relu()? + neg
            }
            Un::Mish => x.mul(&Un::Softplus.tensor(x)?.tanh()?),
            Un::Not => x.eq(0f64),
            Un::Trig(t) => t.tensor(x),
        }
    }

    fn name(self) -> &'static str {
        match self {
            Un::Neg => "Neg",
            Un::Abs => "Abs",
            Un::Exp => "Exp",
            Un::Log => "Log",
            Un::Sqrt => "Sqrt",
            Un::Reciprocal => "Reciprocal",
            Un::Floor => "Floor",
            Un::Ceil => "Ceil",
            Un::Round => "Round",
            Un::Sign => "Sign",
            Un::Erf => "Erf",
            Un::Softplus => "Softplus",
            Un::Softsign => "Softsign",
            Un::Elu(_) => "Elu",
            Un::Selu { .. } => "Selu",
            Un::HardSigmoid { .. } => "HardSigmoid",
            Un::HardSwish => "HardSwish",
            Un::Gelu { .. } => "Gelu",
            Un::Celu(_) => "Celu",
            Un::Mish => "Mish",
            Un::Not => "Not",
            Un::Trig(t) => t.name(),
        }
    }

    fn of_node(ctx: &BuildCtx) -> Result<Un> {
        let a = &ctx.attrs;
        Ok(match ctx.op {
            "Neg" => Un::Neg,
            "Abs" => Un::Abs,
            "Exp" => Un::Exp,
            "Log" => Un::Log,
            "Sqrt" => Un::Sqrt,
            "Reciprocal" => Un::Reciprocal,
            "Floor" => Un::Floor,
            "Ceil" => Un::Ceil,
            "Round" => Un::Round,
            "Sign" => Un::Sign,
            "Erf" => Un::Erf,
            "Softplus" => Un::Softplus,
            "Softsign" => Un::Softsign,
            "Elu" => Un::Elu(a.float_or("alpha", 1.0)?),
            "Selu" => Un::Selu {
                alpha: a.float_or("alpha", SELU_ALPHA)?,
                gamma: a.float_or("gamma", SELU_GAMMA)?,
            },
            "HardSigmoid" => Un::HardSigmoid {
                alpha: a.float_or("alpha", 0.2)?,
                beta: a.float_or("beta", 0.5)?,
            },
            "HardSwish" => Un::HardSwish,
            "Gelu" => match a.string_or("approximate", "none")?.as_str() {
                "none" => Un::Gelu { tanh: false },
                "tanh" => Un::Gelu { tanh: true },
                other => {
                    return Err(ctx.err(format!(
                        "approximate must be \"none\" or \"tanh\", got \"{other}\""
                    )))
                }
            },
            "Celu" => {
                let alpha = a.float_or("alpha", 1.0)?;
                if alpha == 0.0 {
                    return Err(ctx.err("alpha must not be 0"));
                }
                Un::Celu(alpha)
            }
            "Mish" => Un::Mish,
            "Not" => Un::Not,
            op => match Trig::ALL.iter().find(|(n, _)| *n == op) {
                Some(&(_, t)) => Un::Trig(t),
                None => return Err(ctx.err("not a unary op")),
            },
        })
    }
}

#[derive(Debug)]
struct UnaryKernel(Un);

impl Kernel for UnaryKernel {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        if self.0 != Un::Not {
            let host = with_host_f32(x, |xs| xs.iter().map(|&v| self.0.scalar(v)).collect::<Vec<f32>>());
            if let Some(v) = host {
                return Ok(vec![host_tensor(v, x.dims())?]);
            }
        }
        Ok(vec![self.0.tensor(x)?])
    }

    fn label(&self) -> String {
        self.0.name().to_string()
    }
}

fn build_unary(ctx: &BuildCtx) -> Result<Built> {
    let op = Un::of_node(ctx)?;
    let x = ctx.input(0)?;
    match op {
        Un::Not if x.dtype != DType::U8 => {
            return Err(ctx.err(format!("expects a bool input, got {:?}", x.dtype)));
        }
        Un::Not => {}
        Un::Neg | Un::Abs | Un::Sign if matches!(x.dtype, DType::I64) => {}
        _ if !is_float(x.dtype) => {
            return Err(ctx.err(format!("expects a float input, got {:?}", x.dtype)));
        }
        _ => {}
    }
    if op == Un::Neg {
        if let Some(f) = dims::fold_neg(x) {
            return Ok(Built::Folded(vec![f]));
        }
    }
    let out = Fact {
        known: Known::Nothing,
        ..x.clone()
    };
    Ok(Built::kernel(UnaryKernel(op), vec![0], vec![out]))
}

/// `IsNaN` and `IsInf` (`detect_positive`, `detect_negative`): a bool
/// per element of any float input.
#[derive(Debug)]
struct Classify {
    nan: bool,
    pos_inf: bool,
    neg_inf: bool,
}

impl Kernel for Classify {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        let v: Vec<u8> = x
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?
            .into_iter()
            .map(|v| {
                u8::from(
                    (self.nan && v.is_nan())
                        || (self.pos_inf && v == f64::INFINITY)
                        || (self.neg_inf && v == f64::NEG_INFINITY),
                )
            })
            .collect();
        Ok(vec![Tensor::from_vec(v, x.dims(), x.device())?])
    }

    fn label(&self) -> String {
        if self.nan { "IsNaN" } else { "IsInf" }.to_string()
    }
}

fn build_classify(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    if !is_float(x.dtype) {
        return Err(ctx.err(format!("expects a float input, got {:?}", x.dtype)));
    }
    let flag = |name: &str| -> Result<bool> {
        match ctx.attrs.int_or(name, 1)? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(ctx.err(format!("{name} must be 0 or 1, got {v}"))),
        }
    };
    let kernel = match ctx.op {
        "IsNaN" => Classify {
            nan: true,
            pos_inf: false,
            neg_inf: false,
        },
        _ => Classify {
            nan: false,
            pos_inf: flag("detect_positive")?,
            neg_inf: flag("detect_negative")?,
        },
    };
    let out = Fact {
        dtype: DType::U8,
        known: Known::Nothing,
        ..x.clone()
    };
    Ok(Built::kernel(kernel, vec![0], vec![out]))
}

pub(super) fn register(r: &mut Registry) {
    r.add("IsNaN", build_classify);
    r.add("IsInf", build_classify);
    for op in [
        "Neg",
        "Abs",
        "Exp",
        "Log",
        "Sqrt",
        "Reciprocal",
        "Floor",
        "Ceil",
        "Round",
        "Sign",
        "Erf",
        "Softplus",
        "Softsign",
        "Elu",
        "Selu",
        "HardSigmoid",
        "HardSwish",
        "Gelu",
        "Celu",
        "Mish",
        "Not",
    ] {
        r.add(op, build_unary);
    }
    for (op, _) in Trig::ALL {
        r.add(op, build_unary);
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_util::*;
    use super::*;
    use candle_core::Device;

    fn un(op: &str, attrs: Vec<candle_onnx::onnx::AttributeProto>, v: &[f32]) -> Vec<f32> {
        f32s(&eval(op, 20, attrs, &[In::Rt(t1(v))]))
    }

    const GRID: [f32; 13] = [
        -20., -3.5, -2.5, -1.5, -1., -0.5, -0.1, 0., 0.1, 0.5, 1.5, 2.5, 20.,
    ];

    #[test]
    fn simple_math() {
        assert_eq!(un("Neg", vec![], &[1., -2.]), [-1., 2.]);
        assert_eq!(un("Abs", vec![], &[-1.5, 2.]), [1.5, 2.]);
        assert_close(&un("Exp", vec![], &[0., 1.]), &[1., std::f32::consts::E], 1e-6);
        assert_close(&un("Log", vec![], &[1., std::f32::consts::E]), &[0., 1.], 1e-6);
        assert_eq!(un("Sqrt", vec![], &[4., 9.]), [2., 3.]);
        assert_eq!(un("Reciprocal", vec![], &[4., -0.5]), [0.25, -2.]);
        assert_eq!(un("Floor", vec![], &[-1.5, 1.5]), [-2., 1.]);
        assert_eq!(un("Ceil", vec![], &[-1.5, 1.5]), [-1., 2.]);
        assert_eq!(un("Sign", vec![], &[-3., 0., 2.]), [-1., 0., 1.]);
        assert_close(
            &un("Erf", vec![], &[0., 1., -1.]),
            &[0., 0.842_700_8, -0.842_700_8],
            1e-6,
        );
    }

    #[test]
    fn trigonometric_ops_on_both_paths() {
        let v = [-0.9f32, -0.5, 0.0, 0.25, 0.9];
        for (name, t) in Trig::ALL {
            let host = un(name, vec![], &v);
            let dev = f32s(&Un::Trig(t).tensor(&t1(&v)).unwrap());
            // The same f64 computation: bit for bit (NaN outside Acosh's domain).
            for i in 0..v.len() {
                assert_eq!(host[i].to_bits(), dev[i].to_bits(), "{name}({})", v[i]);
            }
        }
        assert_close(
            &un("Sin", vec![], &[0.0, std::f32::consts::FRAC_PI_2]),
            &[0.0, 1.0],
            1e-7,
        );
        assert_close(
            &un("Cos", vec![], &[0.0, std::f32::consts::PI]),
            &[1.0, -1.0],
            1e-7,
        );
        assert_close(&un("Atanh", vec![], &[0.5]), &[0.549_306_1], 1e-6);
        // f64 stays f64: no trip through f32.
        let x = Tensor::new(&[1e-10f64], &Device::Cpu).unwrap();
        let y: Vec<f64> = Un::Trig(Trig::Sin).tensor(&x).unwrap().to_vec1().unwrap();
        assert_eq!(y, [1e-10f64.sin()]);
    }

    #[test]
    fn is_nan_and_is_inf() {
        let v = [1.0f32, f32::NAN, f32::INFINITY, f32::NEG_INFINITY];
        let bools = |t: Tensor| t.to_vec1::<u8>().unwrap();
        assert_eq!(bools(eval("IsNaN", 20, vec![], &[In::Rt(t1(&v))])), [0, 1, 0, 0]);
        assert_eq!(bools(eval("IsInf", 20, vec![], &[In::Rt(t1(&v))])), [0, 0, 1, 1]);
        assert_eq!(
            bools(eval(
                "IsInf",
                20,
                vec![attr_i("detect_negative", 0)],
                &[In::Rt(t1(&v))]
            )),
            [0, 0, 1, 0]
        );
        assert_eq!(
            bools(eval(
                "IsInf",
                20,
                vec![attr_i("detect_positive", 0)],
                &[In::Rt(t1(&v))]
            )),
            [0, 0, 0, 1]
        );
    }

    #[test]
    fn round_half_to_even() {
        let v = [0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 2.4, 2.6, -2.6, 3.0];
        let want = [0., 2., 2., -0., -2., -2., 2., 3., -3., 3.];
        assert_eq!(un("Round", vec![], &v), want);
        assert_eq!(f32s(&Un::Round.tensor(&t1(&v)).unwrap()), want);
    }

    #[test]
    fn activations() {
        assert_close(
            &un("Softplus", vec![], &[0., 100., -100.]),
            &[std::f32::consts::LN_2, 100., 0.],
            1e-6,
        );
        assert_eq!(un("Softsign", vec![], &[1., -3.]), [0.5, -0.75]);
        let e = (-1f32).exp_m1();
        assert_close(&un("Elu", vec![], &[-1., 2.]), &[e, 2.], 1e-6);
        assert_close(
            &un("Elu", vec![attr_f("alpha", 0.5)], &[-1., 2.]),
            &[0.5 * e, 2.],
            1e-6,
        );
        assert_close(
            &un("Selu", vec![], &[-1., 2.]),
            &[1.050_701 * 1.673_263_2 * e, 2.101_402],
            1e-6,
        );
        assert_close(
            &un("HardSigmoid", vec![], &[-3., 0., 1., 3.]),
            &[0., 0.5, 0.7, 1.],
            1e-6,
        );
        let hs = vec![attr_f("alpha", 0.5), attr_f("beta", 0.25)];
        assert_close(&un("HardSigmoid", hs, &[-1., 0., 1.]), &[0., 0.25, 0.75], 1e-6);
        assert_close(
            &un("HardSwish", vec![], &[-4., -1., 0., 1., 4.]),
            &[0., -1. / 3., 0., 2. / 3., 4.],
            1e-6,
        );
        assert_close(
            &un("Gelu", vec![], &[-1., 0., 1.]),
            &[-0.158_655_25, 0., 0.841_344_7],
            1e-6,
        );
        let tanh = vec![attr_s("approximate", "tanh")];
        assert_close(
            &un("Gelu", tanh, &[-1., 0., 1.]),
            &[-0.158_808, 0., 0.841_192],
            1e-5,
        );
        assert!(build(
            "Gelu",
            20,
            vec![attr_s("approximate", "fast")],
            &[In::Rt(t1(&[1.]))],
            1
        )
        .is_err());
        assert_close(
            &un("Celu", vec![attr_f("alpha", 2.)], &[-2., 3.]),
            &[2. * (-1f32).exp_m1(), 3.],
            1e-6,
        );
        // mish(1) = tanh(ln(1 + e)) = 0.865098...
        assert_close(&un("Mish", vec![], &[0., 1.]), &[0., 0.865_098_4], 1e-6);
    }

    #[test]
    fn candle_path_matches_host_path() {
        let ops = [
            Un::Neg,
            Un::Abs,
            Un::Exp,
            Un::Floor,
            Un::Ceil,
            Un::Round,
            Un::Sign,
            Un::Erf,
            Un::Softplus,
            Un::Softsign,
            Un::Elu(0.7),
            Un::Selu {
                alpha: SELU_ALPHA,
                gamma: SELU_GAMMA,
            },
            Un::HardSigmoid {
                alpha: 0.2,
                beta: 0.5,
            },
            Un::HardSwish,
            Un::Gelu { tanh: false },
            Un::Gelu { tanh: true },
            Un::Celu(1.5),
            Un::Mish,
        ];
        let x = t1(&GRID);
        for op in ops {
            let host: Vec<f32> = GRID.iter().map(|&v| op.scalar(v)).collect();
            let dev = f32s(&op.tensor(&x).unwrap());
            assert_close(&dev, &host, 1e-5);
            // F64 goes through candle ops too.
            let d64 = f32s(&op.tensor(&x.to_dtype(DType::F64).unwrap()).unwrap());
            assert_close(&d64, &host, 1e-5);
        }
    }

    #[test]
    fn integer_and_bool_inputs() {
        let x = || In::Rt(ti(&[-3, 0, 5], &[3]));
        assert_eq!(i64s(&eval("Neg", 13, vec![], &[x()])), [3, 0, -5]);
        assert_eq!(i64s(&eval("Abs", 13, vec![], &[x()])), [3, 0, 5]);
        assert_eq!(i64s(&eval("Sign", 13, vec![], &[x()])), [-1, 0, 1]);
        assert!(build("Exp", 13, vec![], &[x()], 1).is_err());
        let b = In::Rt(Tensor::new(&[0u8, 1], &Device::Cpu).unwrap());
        assert_eq!(eval("Not", 1, vec![], &[b]).to_vec1::<u8>().unwrap(), [1, 0]);
        assert!(build("Not", 1, vec![], &[In::Rt(t1(&[1.]))], 1).is_err());
    }

    #[test]
    fn non_contiguous_input_uses_candle_path() {
        let x = tn(&[1., -2., 3., -4.], &[2, 2]).t().unwrap();
        let out = UnaryKernel(Un::Abs).run(&[x], &RunCtx { batch: 1 }).unwrap();
        assert_eq!(f32s(&out[0]), [1., 3., 2., 4.]);
    }
}
