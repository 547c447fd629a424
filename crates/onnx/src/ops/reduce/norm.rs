//! LayerNormalization (opset 17) and InstanceNormalization.

use candle_core::{DType, Tensor};

use super::like;
use crate::error::Result;
use crate::fact::{Dim, Fact};
use crate::ops::elementwise::{broadcast_all, expect_float, host_tensor, same_dtype, with_host_f32};
use crate::ops::{BuildCtx, Built, Kernel, Registry, RunCtx};

/// A parameter input (scale, bias): absent, captured, or given at run time.
#[derive(Debug, Clone)]
enum Param {
    Absent,
    Const(Tensor),
    Runtime,
}

impl Param {
    fn of(ctx: &BuildCtx, i: usize, inputs: &mut Vec<usize>) -> Param {
        match ctx.opt_input(i) {
            None => Param::Absent,
            Some(f) => match f.as_const() {
                Some(t) => Param::Const(t.clone()),
                None => {
                    inputs.push(i);
                    Param::Runtime
                }
            },
        }
    }

    /// The value, taking the next run-time input when needed.
    fn get<'a>(&'a self, inputs: &'a [Tensor], next: &mut usize) -> candle_core::Result<Option<&'a Tensor>> {
        Ok(match self {
            Param::Absent => None,
            Param::Const(t) => Some(t),
            Param::Runtime => {
                let t = inputs
                    .get(*next)
                    .ok_or_else(|| candle_core::Error::Msg("missing a run-time parameter input".into()))?;
                *next += 1;
                Some(t)
            }
        })
    }
}

#[derive(Debug)]
struct LayerNorm {
    axis: usize,
    eps: f32,
    scale: Param,
    bias: Param,
    /// 1 (Y) or 3 (Y, Mean, InvStdDev).
    n_outputs: usize,
    stash: DType,
}

/// Host pass: per row of `inner` values, returns (y, means, inv_stds).
fn layer_norm_host(
    xs: &[f32],
    inner: usize,
    eps: f32,
    scale: &[f32],
    bias: Option<&[f32]>,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let rows = xs.len() / inner;
    let mut y = vec![0f32; xs.len()];
    let (mut means, mut invs) = (Vec::with_capacity(rows), Vec::with_capacity(rows));
    for (row, out) in xs.chunks(inner).zip(y.chunks_mut(inner)) {
        let mean = row.iter().sum::<f32>() / inner as f32;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / inner as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for (j, (o, v)) in out.iter_mut().zip(row).enumerate() {
            *o = (v - mean) * inv * scale[j] + bias.map_or(0.0, |b| b[j]);
        }
        means.push(mean);
        invs.push(inv);
    }
    (y, means, invs)
}

impl Kernel for LayerNorm {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        let mut next = 1;
        let scale = self
            .scale
            .get(inputs, &mut next)?
            .ok_or_else(|| candle_core::Error::Msg("LayerNormalization needs a scale".into()))?;
        let bias = self.bias.get(inputs, &mut next)?;
        super::check_rank(x, self.axis)?;
        let dims = x.dims();
        let outer: usize = dims[..self.axis].iter().product();
        let inner: usize = dims[self.axis..].iter().product();
        let mut stat_dims = dims[..self.axis].to_vec();
        stat_dims.resize(dims.len(), 1);
        if inner == 0 || outer == 0 {
            let stat = Tensor::zeros(stat_dims, self.stash, x.device())?;
            return Ok([x.clone(), stat.clone(), stat]
                .into_iter()
                .take(self.n_outputs)
                .collect());
        }
        // Host path: f32 everywhere, parameters exactly the normalised block.
        let host = with_host_f32(x, |xs| {
            with_host_f32(scale, |sc| {
                if sc.len() != inner {
                    return None;
                }
                match bias {
                    None => Some(layer_norm_host(xs, inner, self.eps, sc, None)),
                    Some(b) => with_host_f32(b, |bs| {
                        (bs.len() == inner).then(|| layer_norm_host(xs, inner, self.eps, sc, Some(bs)))
                    })
                    .flatten(),
                }
            })
            .flatten()
        })
        .flatten();
        let (y, mean, inv) = match host {
            Some((y, m, i)) => (
                host_tensor(y, dims)?,
                host_tensor(m, &stat_dims)?,
                host_tensor(i, &stat_dims)?,
            ),
            None => {
                let x2 = x.reshape((outer, inner))?;
                let mean = x2.mean_keepdim(1)?;
                let c = x2.broadcast_sub(&mean)?;
                let inv = (c.sqr()?.mean_keepdim(1)? + self.eps as f64)?.sqrt()?.recip()?;
                let mut y = c.broadcast_mul(&inv)?.reshape(dims)?.broadcast_mul(scale)?;
                if let Some(b) = bias {
                    y = y.broadcast_add(b)?;
                }
                (
                    y,
                    mean.reshape(stat_dims.as_slice())?,
                    inv.reshape(stat_dims.as_slice())?,
                )
            }
        };
        if y.dims() != dims {
            return Err(candle_core::Error::Msg(format!(
                "scale/bias broadcast the output to {:?}, not the input shape {dims:?}",
                y.dims()
            )));
        }
        let mut outs = vec![y];
        if self.n_outputs > 1 {
            outs.push(mean.to_dtype(self.stash)?);
            outs.push(inv.to_dtype(self.stash)?);
        }
        outs.truncate(self.n_outputs);
        Ok(outs)
    }

    fn label(&self) -> String {
        format!("LayerNormalization({})", self.axis)
    }
}

fn stash_dtype(ctx: &BuildCtx) -> Result<DType> {
    Ok(match ctx.attrs.int_or("stash_type", 1)? {
        1 => DType::F32,
        10 => DType::F16,
        11 => DType::F64,
        16 => DType::BF16,
        other => return Err(ctx.err(format!("unsupported stash_type {other}"))),
    })
}

fn build_layer_norm(ctx: &BuildCtx) -> Result<Built> {
    let x = expect_float(ctx, 0)?;
    let shape = ctx.shape(0)?;
    let rank = shape.len();
    let axis = ctx.axis(ctx.attrs.int_or("axis", -1)?, rank)?;
    let eps = ctx.attrs.float_or("epsilon", 1e-5)?;
    let stash = stash_dtype(ctx)?;
    ctx.input(1)?;
    let mut params = vec![1];
    if ctx.opt_input(2).is_some() {
        params.push(2);
    }
    let mut all = vec![0];
    all.extend(&params);
    same_dtype(ctx, &all)?;
    if let Some(b) = broadcast_all(ctx, &all)? {
        if b.len() != rank {
            return Err(ctx.err(format!(
                "scale {} does not broadcast to the input {}",
                ctx.input(1)?.shape_string(),
                x.shape_string()
            )));
        }
    }
    let mut inputs = vec![0];
    let scale = Param::of(ctx, 1, &mut inputs);
    let bias = Param::of(ctx, 2, &mut inputs);
    let n_outputs = ctx.n_outputs.clamp(1, 3);
    let stat_shape: Vec<Dim> = shape
        .iter()
        .enumerate()
        .map(|(i, &d)| if i < axis { d } else { Dim::known(1) })
        .collect();
    let mut outs = vec![
        like(x),
        Fact::new(stash, stat_shape.clone()),
        Fact::new(stash, stat_shape),
    ];
    outs.truncate(n_outputs);
    let k = LayerNorm {
        axis,
        eps,
        scale,
        bias,
        n_outputs,
        stash,
    };
    Ok(Built::kernel(k, inputs, outs))
}

#[derive(Debug)]
struct InstanceNorm {
    eps: f32,
    scale: Param,
    bias: Param,
}

impl Kernel for InstanceNorm {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        let mut next = 1;
        let missing = || candle_core::Error::Msg("InstanceNormalization needs scale and B".into());
        let scale = self.scale.get(inputs, &mut next)?.ok_or_else(missing)?;
        let bias = self.bias.get(inputs, &mut next)?.ok_or_else(missing)?;
        super::check_rank(x, 2)?;
        let dims = x.dims();
        let (n, c) = (dims[0], dims[1]);
        let s: usize = dims[2..].iter().product();
        if x.elem_count() == 0 {
            return Ok(vec![x.clone()]);
        }
        let x3 = x.reshape((n, c, s))?;
        let mean = x3.mean_keepdim(2)?;
        let cen = x3.broadcast_sub(&mean)?;
        let inv = (cen.sqr()?.mean_keepdim(2)? + self.eps as f64)?.sqrt()?.recip()?;
        let y = cen
            .broadcast_mul(&inv)?
            .broadcast_mul(&scale.reshape((1, c, 1))?)?
            .broadcast_add(&bias.reshape((1, c, 1))?)?;
        Ok(vec![y.reshape(dims)?])
    }

    fn label(&self) -> String {
        "InstanceNormalization".into()
    }
}

fn build_instance_norm(ctx: &BuildCtx) -> Result<Built> {
    let x = expect_float(ctx, 0)?;
    let shape = ctx.shape(0)?;
    if shape.len() < 2 {
        return Err(ctx.err(format!("expects an input [N, C, ...], got {}", x.shape_string())));
    }
    ctx.input(1)?;
    ctx.input(2)?;
    same_dtype(ctx, &[0, 1, 2])?;
    for i in [1, 2] {
        let p = ctx.shape(i)?;
        if p.len() != 1 || (p[0] != shape[1] && p[0].as_known().is_some() && shape[1].as_known().is_some()) {
            return Err(ctx.err(format!(
                "input {i} must have shape [C] = [{}], got {}",
                shape[1],
                ctx.input(i)?.shape_string()
            )));
        }
    }
    let eps = ctx.attrs.float_or("epsilon", 1e-5)?;
    let mut inputs = vec![0];
    let scale = Param::of(ctx, 1, &mut inputs);
    let bias = Param::of(ctx, 2, &mut inputs);
    Ok(Built::kernel(
        InstanceNorm { eps, scale, bias },
        inputs,
        vec![like(x)],
    ))
}

pub(super) fn register(r: &mut Registry) {
    r.add("LayerNormalization", build_layer_norm);
    r.add("InstanceNormalization", build_instance_norm);
}

#[cfg(test)]
mod tests {
    use crate::fact::Dim;
    use crate::ops::elementwise::test_util::*;

    #[test]
    fn layer_norm_last_axis() {
        // Row [1, 2, 3]: mean 2, var 2/3.
        let x = || In::Rt(tn(&[1., 2., 3., 2., 2., 2.], &[2, 3]));
        let scale = || In::Const(t1(&[1., 2., 1.]));
        let bias = || In::Const(t1(&[0., 0., 10.]));
        let inv = 1.0 / (2f32 / 3.0 + 1e-5).sqrt();
        let (out, facts, _) =
            eval_full("LayerNormalization", 17, vec![], &[x(), scale(), bias()], 3, 1).unwrap();
        assert_close(&f32s(&out[0]), &[-inv, 0., 10. + inv, 0., 0., 10.], 1e-5);
        assert_eq!(f32s(&out[1]), [2., 2.]);
        assert_close(&f32s(&out[2]), &[inv, 1. / 1e-5f32.sqrt()], 1e-4);
        assert_eq!(
            facts[1].shape.as_deref(),
            Some(&[Dim::known(2), Dim::known(1)][..])
        );
        // Without bias, with a run-time scale (candle path for the scale check).
        let rt_scale = In::Rt(t1(&[1., 2., 1.]));
        let out = eval(
            "LayerNormalization",
            17,
            vec![attr_f("epsilon", 0.)],
            &[x(), rt_scale],
        );
        let inv = 1.0 / (2f32 / 3.0).sqrt();
        assert_close(&f32s(&out)[..3], &[-inv, 0., inv], 1e-5);
    }

    #[test]
    fn layer_norm_axis_1_of_rank_3_and_candle_path() {
        let v: Vec<f32> = (0..8).map(|i| (i * i) as f32).collect();
        let scale = tn(&[1., 1., 1., 1.], &[2, 2]);
        let host = eval(
            "LayerNormalization",
            17,
            vec![attr_i("axis", 1)],
            &[In::Rt(tn(&v, &[2, 2, 2])), In::Const(scale.clone())],
        );
        // F64 goes through candle ops.
        let x64 = tn(&v, &[2, 2, 2]).to_dtype(candle_core::DType::F64).unwrap();
        let s64 = scale.to_dtype(candle_core::DType::F64).unwrap();
        let dev = eval(
            "LayerNormalization",
            17,
            vec![attr_i("axis", 1)],
            &[In::Rt(x64), In::Const(s64)],
        );
        assert_close(&f32s(&dev), &f32s(&host), 1e-5);
        let row: Vec<f32> = v[..4].to_vec();
        let m = row.iter().sum::<f32>() / 4.;
        let var = row.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / 4.;
        assert_close(&f32s(&host)[..1], &[(row[0] - m) / (var + 1e-5).sqrt()], 1e-5);
    }

    #[test]
    fn instance_norm() {
        // [1, 2, 2]: channel 0 = [1, 3], channel 1 = [5, 5].
        let x = In::Rt(tn(&[1., 3., 5., 5.], &[1, 2, 2]));
        let scale = In::Const(t1(&[2., 1.]));
        let bias = In::Const(t1(&[0., 7.]));
        let out = eval(
            "InstanceNormalization",
            6,
            vec![attr_f("epsilon", 1e-3)],
            &[x, scale, bias],
        );
        let k = 2. / 1.001f32.sqrt();
        assert_close(&f32s(&out), &[-k, k, 7., 7.], 1e-6);
        let bad = build(
            "InstanceNormalization",
            6,
            vec![],
            &[
                In::Rt(tn(&[1., 2.], &[1, 2, 1])),
                In::Const(t1(&[1.])),
                In::Const(t1(&[1.])),
            ],
            1,
        );
        assert!(bad.is_err());
    }
}
