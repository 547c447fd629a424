//! Softmax, LogSoftmax and Hardmax. Before opset 13 the input is coerced to
//! 2-D at `axis` (default 1) and normalised over the whole trailing block;
//! from 13 on over the single `axis` (default -1). All forms subtract the
//! maximum first, so inputs 1e4 apart give no overflow or NaN.

use candle_core::Tensor;

use super::like;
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
                        let sum: f32 = (0..n).map(|k| (xs[at(k)] - m).exp()).sum();
                        let lse = m + sum.ln();
                        for k in 0..n {
                            out[at(k)] = xs[at(k)] - lse;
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

    fn candle(&self, x: &Tensor, (outer, n, inner): (usize, usize, usize)) -> candle_core::Result<Tensor> {
        let x3 = x.reshape((outer, n, inner))?;
        let y = match self.kind {
            Kind::Softmax => {
                let e = x3.broadcast_sub(&x3.max_keepdim(1)?)?.exp()?;
                e.broadcast_div(&e.sum_keepdim(1)?)?
            }
            Kind::LogSoftmax => {
                let c = x3.broadcast_sub(&x3.max_keepdim(1)?)?;
                c.broadcast_sub(&c.exp()?.sum_keepdim(1)?.log()?)?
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
