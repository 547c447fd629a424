//! Softmax, LogSoftmax and Hardmax. Before opset 13 the input is coerced to
//! 2-D at `axis` (default 1) and normalised over the whole trailing block;
//! from 13 on over the single `axis` (default -1). All forms subtract the
//! maximum first, so inputs 1e4 apart give no overflow or NaN.
//!
//! LogSoftmax is `(x - m) - ln_1p(s)`, with `m` the maximum and `s` the sum
//! of `exp(x - m)` over every element but one maximum: the maximum's own
//! log-probability `-ln_1p(s)` keeps its digits when `s` is far below the
//! dtype's epsilon (`m + ln(1 + s)` rounds it to 0; the onnx backend tests
//! `logsoftmax_small_log_probability_*` pin it). f32 lines are summed in
//! f64, f64 lines in f64; other devices compute the same form in candle ops.

use candle_core::{DType, Tensor};

use super::{like, log1p_rest, log_sum_exp_centred};
use crate::error::Result;
use crate::ops::elementwise::{expect_float, host_tensor, with_host_f32};
use crate::ops::{BuildCtx, Built, Kernel, Registry, RunCtx};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Softmax,
    LogSoftmax,
    Hardmax,
}

#[derive(Debug)]
struct SoftmaxKernel {
    kind: Kind,
    axis: usize,
    /// Opset < 13: normalise over every axis from `axis` on.
    coerce_2d: bool,
}

impl SoftmaxKernel {
    /// The input viewed as (outer, n, inner), normalised over n.
    fn split(&self, dims: &[usize]) -> (usize, usize, usize) {
        let outer = dims[..self.axis].iter().product();
        if self.coerce_2d {
            (outer, dims[self.axis..].iter().product(), 1)
        } else {
            (outer, dims[self.axis], dims[self.axis + 1..].iter().product())
        }
    }

    /// One pass per (outer, inner) line on host memory.
    fn host(&self, xs: &[f32], (outer, n, inner): (usize, usize, usize)) -> Vec<f32> {
        let mut out = vec![0f32; xs.len()];
        for o in 0..outer {
            for i in 0..inner {
                let at = |k: usize| (o * n + k) * inner + i;
                let m = (0..n).map(|k| xs[at(k)]).fold(f32::NEG_INFINITY, f32::max);
                match self.kind {
                    Kind::Softmax => {
                        let mut sum = 0f32;
                        for k in 0..n {
                            let e = (xs[at(k)] - m).exp();
                            out[at(k)] = e;
                            sum += e;
                        }
                        for k in 0..n {
                            out[at(k)] /= sum;
                        }
                    }
                    Kind::LogSoftmax => {
                        let l = log1p_rest((0..n).map(|k| f64::from(xs[at(k)] - m)));
                        for k in 0..n {
                            out[at(k)] = (f64::from(xs[at(k)] - m) - l) as f32;
                        }
                    }
                    Kind::Hardmax => {
                        if let Some(k) = (0..n).find(|&k| xs[at(k)] == m) {
                            out[at(k)] = 1.0;
                        }
                    }
                }
            }
        }
        out
    }

    /// LogSoftmax on f64 host values.
    fn host_log_f64(xs: &[f64], (outer, n, inner): (usize, usize, usize)) -> Vec<f64> {
        let mut out = vec![0f64; xs.len()];
        for o in 0..outer {
            for i in 0..inner {
                let at = |k: usize| (o * n + k) * inner + i;
                let m = (0..n).map(|k| xs[at(k)]).fold(f64::NEG_INFINITY, f64::max);
                let l = log1p_rest((0..n).map(|k| xs[at(k)] - m));
                for k in 0..n {
                    out[at(k)] = (xs[at(k)] - m) - l;
                }
            }
        }
        out
    }

    fn candle(&self, x: &Tensor, (outer, n, inner): (usize, usize, usize)) -> candle_core::Result<Tensor> {
        let x3 = x.reshape((outer, n, inner))?;
        let y = match self.kind {
            Kind::Softmax => {
                let e = x3.broadcast_sub(&x3.max_keepdim(1)?)?.exp()?;
                e.broadcast_div(&e.sum_keepdim(1)?)?
            }
            Kind::LogSoftmax => {
                let c = x3.broadcast_sub(&x3.max_keepdim(1)?)?;
                c.broadcast_sub(&log_sum_exp_centred(&c, 1usize)?)?
            }
            Kind::Hardmax => {
                let idx = x3.argmax_keepdim(1)?;
                let pos = Tensor::arange(0u32, n as u32, x.device())?.reshape((1, n, 1))?;
                pos.broadcast_eq(&idx)?.to_dtype(x.dtype())?
            }
        };
        y.reshape(x.dims())
    }
}

impl Kernel for SoftmaxKernel {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        super::check_rank(x, self.axis + usize::from(!self.coerce_2d))?;
        let split = self.split(x.dims());
        if split.1 == 0 || x.elem_count() == 0 {
            return Ok(vec![x.clone()]);
        }
        if let Some(v) = with_host_f32(x, |xs| self.host(xs, split)) {
            return Ok(vec![host_tensor(v, x.dims())?]);
        }
        if self.kind == Kind::LogSoftmax && x.device().is_cpu() && x.dtype() == DType::F64 {
            let xs = x.flatten_all()?.to_vec1::<f64>()?;
            let v = Self::host_log_f64(&xs, split);
            return Ok(vec![Tensor::from_vec(v, x.dims(), x.device())?]);
        }
        Ok(vec![self.candle(x, split)?])
    }

    fn label(&self) -> String {
        format!("{:?}({})", self.kind, self.axis)
    }
}

fn build(ctx: &BuildCtx) -> Result<Built> {
    let kind = match ctx.op {
        "Softmax" => Kind::Softmax,
        "LogSoftmax" => Kind::LogSoftmax,
        "Hardmax" => Kind::Hardmax,
        _ => return Err(ctx.err("not a softmax op")),
    };
    let x = expect_float(ctx, 0)?;
    let rank = ctx.shape(0)?.len();
    if rank == 0 {
        return Err(ctx.err("expects an input of rank >= 1, got a scalar"));
    }
    let coerce_2d = ctx.opset < 13;
    let axis = ctx.attrs.int_or("axis", if coerce_2d { 1 } else { -1 })?;
    // Before 13, axis == rank is a 2-D view [all, 1]: a block of one element.
    let axis = if coerce_2d && axis == rank as i64 {
        rank
    } else {
        ctx.axis(axis, rank)?
    };
    Ok(Built::kernel(
        SoftmaxKernel {
            kind,
            axis,
            coerce_2d,
        },
        vec![0],
        vec![like(x)],
    ))
}

pub(super) fn register(r: &mut Registry) {
    for op in ["Softmax", "LogSoftmax", "Hardmax"] {
        r.add(op, build);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::elementwise::test_util::*;

    fn softmax(v: &[f32]) -> Vec<f32> {
        let m = v.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let s: f32 = v.iter().map(|x| (x - m).exp()).sum();
        v.iter().map(|x| (x - m).exp() / s).collect()
    }

    /// Shape [2, 2, 2] = [[[1, 2], [3, 4]], [[0, 0], [0, 1]]].
    fn x222() -> Tensor {
        tn(&[1., 2., 3., 4., 0., 0., 0., 1.], &[2, 2, 2])
    }

    #[test]
    fn opset11_axis1_normalises_the_trailing_block() {
        let out = f32s(&eval("Softmax", 11, vec![attr_i("axis", 1)], &[In::Rt(x222())]));
        let want: Vec<f32> = [softmax(&[1., 2., 3., 4.]), softmax(&[0., 0., 0., 1.])].concat();
        assert_close(&out, &want, 1e-6);
        // The default axis before 13 is 1.
        assert_close(
            &f32s(&eval("Softmax", 11, vec![], &[In::Rt(x222())])),
            &want,
            1e-6,
        );
    }

    #[test]
    fn opset13_single_axis() {
        // Default -1: each innermost pair.
        let out = f32s(&eval("Softmax", 13, vec![], &[In::Rt(x222())]));
        let want: Vec<f32> = [[1., 2.], [3., 4.], [0., 0.], [0., 1.]]
            .iter()
            .flat_map(|p| softmax(p))
            .collect();
        assert_close(&out, &want, 1e-6);
        // axis = 1 on rank 3: over the middle axis, strided.
        let out = f32s(&eval("Softmax", 13, vec![attr_i("axis", 1)], &[In::Rt(x222())]));
        let (a, b, c, d) = (
            softmax(&[1., 3.]),
            softmax(&[2., 4.]),
            softmax(&[0., 0.]),
            softmax(&[0., 1.]),
        );
        assert_close(&out, &[a[0], b[0], a[1], b[1], c[0], d[0], c[1], d[1]], 1e-6);
    }

    #[test]
    fn extreme_inputs_give_no_nan() {
        let x = In::Rt(tn(&[0., 1e4, -1e4, 2e4], &[1, 4]));
        let out = f32s(&eval("Softmax", 13, vec![], &[x]));
        assert!(out.iter().all(|v| v.is_finite()), "{out:?}");
        assert_close(&out, &[0., 0., 0., 1.], 1e-6);
        let x = In::Rt(tn(&[0., 1e4], &[1, 2]));
        let out = f32s(&eval("LogSoftmax", 13, vec![], &[x]));
        assert_close(&out, &[-1e4, 0.], 1e-6);
    }

    /// The onnx backend test `logsoftmax_small_log_probability`: the
    /// maximum's log-probability is `-ln_1p(exp(-d))`, far below f32's
    /// epsilon for d = 20 and below f64's for d = 40, and must keep its
    /// digits (it rounded to 0), on the host and candle paths, in f32 and f64.
    #[test]
    fn log_softmax_keeps_tiny_log_probabilities() {
        for d in [1.0f64, 17.0, 20.0, 40.0, 80.0, 700.0] {
            let x = [0.0, -d, 0.0 - d / 2.0];
            let l = ((-d).exp() + (-d / 2.0).exp()).ln_1p();
            let want = [-l, -d - l, -d / 2.0 - l];
            // Past f32's range the value underflows to 0, as it must.
            let close = |got: f64, w: f64, rtol: f64| (got - w).abs() <= rtol * w.abs() + 1e-300;
            let close32 = |got: f32, w: f64| close(got as f64, w, 1e-6) || (w as f32 == 0.0 && got == 0.0);
            let k = SoftmaxKernel {
                kind: Kind::LogSoftmax,
                axis: 1,
                coerce_2d: false,
            };
            let split = (1, 3, 1);
            let f32_x: Vec<f32> = x.iter().map(|&v| v as f32).collect();
            let host32 = k.host(&f32_x, split);
            let host64 = SoftmaxKernel::host_log_f64(&x, split);
            let t64 = Tensor::new(&x[..], &candle_core::Device::Cpu)
                .unwrap()
                .reshape((1, 3))
                .unwrap();
            let dev64: Vec<f64> = k
                .candle(&t64, split)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            for j in 0..3 {
                assert!(
                    close32(host32[j], want[j]),
                    "f32 d={d} j={j}: {} vs {}",
                    host32[j],
                    want[j]
                );
                assert!(
                    close(host64[j], want[j], 1e-12),
                    "f64 d={d} j={j}: {} vs {}",
                    host64[j],
                    want[j]
                );
                assert!(
                    close(dev64[j], want[j], 1e-12),
                    "candle d={d} j={j}: {} vs {}",
                    dev64[j],
                    want[j]
                );
            }
        }
        // Ties at the maximum: each is ln(1/k) exactly as far as f64 goes.
        let k = SoftmaxKernel {
            kind: Kind::LogSoftmax,
            axis: 1,
            coerce_2d: false,
        };
        let out = SoftmaxKernel::host_log_f64(&[3.0, 3.0, 3.0, -1e4], (1, 4, 1));
        assert!((out[0] + 3f64.ln()).abs() < 1e-15, "{out:?}");
        let t = Tensor::new(&[[3.0f64, 3.0, 3.0, -1e4]], &candle_core::Device::Cpu).unwrap();
        let dev: Vec<f64> = k
            .candle(&t, (1, 4, 1))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!((dev[1] + 3f64.ln()).abs() < 1e-15, "{dev:?}");
        // NaN lines stay NaN.
        assert!(k.host(&[1.0, f32::NAN], (1, 2, 1)).iter().all(|v| v.is_nan()));
    }

    #[test]
    fn log_softmax_and_hardmax() {
        let x = || In::Rt(tn(&[1., 2., 3., 3., 1., 0.], &[2, 3]));
        let out = f32s(&eval("LogSoftmax", 13, vec![], &[x()]));
        let want: Vec<f32> = [softmax(&[1., 2., 3.]), softmax(&[3., 1., 0.])]
            .concat()
            .iter()
            .map(|v| v.ln())
            .collect();
        assert_close(&out, &want, 1e-6);
        assert_eq!(
            f32s(&eval("Hardmax", 13, vec![], &[x()])),
            [0., 0., 1., 1., 0., 0.]
        );
        // Ties go to the first index; opset 11 coerces [2,3] at axis 0 to one block.
        let ties = In::Rt(tn(&[5., 5., 1., 5.], &[2, 2]));
        assert_eq!(
            f32s(&eval("Hardmax", 11, vec![attr_i("axis", 0)], &[ties])),
            [1., 0., 0., 0.]
        );
    }

    #[test]
    fn candle_path_matches_host_path() {
        let x = x222();
        for kind in [Kind::Softmax, Kind::LogSoftmax, Kind::Hardmax] {
            for (axis, coerce_2d) in [(0, false), (1, false), (2, false), (0, true), (1, true)] {
                let k = SoftmaxKernel {
                    kind,
                    axis,
                    coerce_2d,
                };
                let split = k.split(x.dims());
                let host = k.host(&f32s(&x), split);
                let dev = f32s(&k.candle(&x, split).unwrap());
                assert_close(&dev, &host, 1e-6);
            }
        }
    }

    #[test]
    fn integer_input_is_refused() {
        let r =
            crate::ops::elementwise::test_util::build("Softmax", 13, vec![], &[In::Rt(ti(&[1, 2], &[2]))], 1);
        assert!(r.is_err());
    }
}
