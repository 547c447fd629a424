//! `BatchNormalization` in inference mode (opsets 1, 6, 7, 9, 14, 15):
//! `y = scale * (x - mean) / sqrt(var + epsilon) + B`.
//!
//! With constant parameters (the usual case) the op is folded at build time
//! into a per-channel affine `y = a[c] * x + b[c]`, run as one host pass on
//! CPU f32 data (with a fused activation / bias, if the planner gives one)
//! or as two broadcast candle ops elsewhere. Parameters computed at run time
//! are evaluated with candle ops.
//!
//! Before opset 9, `spatial = 0` gives per-activation parameters of shape
//! `[C, D1, ...]`; this is supported on the candle path.
//!
//! Training mode (`training_mode = 1` from opset 14, or the extra mean /
//! variance outputs of older opsets) is refused.

use candle_core::{DType, Device, Tensor};
use legible_core::kernel_bail;

use super::super::activation::Activation;
use super::super::{Absorb, BuildCtx, Built, Kernel, RunCtx};
use super::{is_float, to_host_f64};
use crate::error::Result;
use crate::fact::{Dim, Fact};
use legible_core::engine::host::{is_cpu_f32, with_contiguous_f32};

pub(super) struct BatchNormKernel {
    /// `y = a * x + b`, `a`/`b` shaped `[1, C, 1, ...]` (or `[1, C, D...]`
    /// for spatial = 0) on the model device.
    a: Tensor,
    b: Tensor,
    /// Host copies for the per-channel fast path (None for spatial = 0 or
    /// non-f32 models).
    host: Option<(Vec<f32>, Vec<f32>)>,
    act: Option<Activation>,
    /// The input's rank, when known at plan time (for bias fusion).
    rank: Option<usize>,
    pub(super) force_candle: bool,
}

impl std::fmt::Debug for BatchNormKernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.label())
    }
}

pub(super) fn build(ctx: &BuildCtx) -> Result<Built> {
    match build_kernel(ctx)? {
        Some((k, outputs)) => Ok(Built::kernel(k, vec![0], outputs)),
        None => build_dynamic(ctx),
    }
}

/// Checks common to both forms; returns (epsilon, spatial, output fact).
fn check(ctx: &BuildCtx) -> Result<(f64, bool, Fact)> {
    let x = ctx.input(0)?;
    if !is_float(x.dtype) {
        return Err(ctx.err(format!("expects a float input, got {:?}", x.dtype)));
    }
    if ctx.opset >= 14 && ctx.attrs.int_or("training_mode", 0)? != 0 {
        return Err(ctx.err("training_mode = 1 is not supported (inference only)"));
    }
    if ctx.n_outputs > 1 {
        return Err(ctx.err(format!(
            "{} outputs requested: only Y (inference mode) is supported, not the training-mode mean/variance outputs",
            ctx.n_outputs
        )));
    }
    for i in 1..5 {
        ctx.input(i)?;
    }
    let eps = ctx.attrs.float_or("epsilon", 1e-5)? as f64;
    let spatial = ctx.opset >= 9 || ctx.attrs.int_or("spatial", 1)? != 0;
    if let Some(r) = x.rank() {
        if r < 2 {
            return Err(ctx.err(format!(
                "X {} must have rank 2 or more (N, C, ...)",
                x.shape_string()
            )));
        }
    }
    let out = match &x.shape {
        Some(s) => Fact::new(x.dtype, s.clone()),
        None => Fact::unknown_shape(x.dtype),
    };
    Ok((eps, spatial, out))
}

/// The folded kernel, or None when a parameter is not constant.
pub(super) fn build_kernel(ctx: &BuildCtx) -> Result<Option<(BatchNormKernel, Vec<Fact>)>> {
    let (eps, spatial, out) = check(ctx)?;
    let x = ctx.input(0)?;
    let mut params = Vec::with_capacity(4);
    for (i, name) in [(1, "scale"), (2, "B"), (3, "mean"), (4, "var")] {
        match ctx.input(i)?.as_const() {
            Some(t) => params.push((name, t)),
            None => return Ok(None),
        }
    }
    let shape = params[0].1.dims().to_vec();
    let mut vals = Vec::with_capacity(4);
    for (name, t) in &params {
        if t.dims() != shape.as_slice() {
            return Err(ctx.err(format!("{name} has shape {:?}, scale has {shape:?}", t.dims())));
        }
        vals.push(to_host_f64(t).map_err(|e| ctx.err(format!("{name}: {e}")))?);
    }
    let channels = ctx
        .input(0)?
        .shape
        .as_deref()
        .and_then(|s| s.get(1).copied())
        .and_then(Dim::as_known);
    if spatial {
        if shape.len() != 1 || channels.is_some_and(|c| c as usize != shape[0]) {
            return Err(ctx.err(format!(
                "scale/B/mean/var must be 1-D with one value per channel of X {}, got {shape:?}",
                x.shape_string()
            )));
        }
    } else if let Some(xs) = &x.shape {
        let want: Vec<Dim> = xs[1..].to_vec();
        let got: Vec<Dim> = shape.iter().map(|&d| Dim::known(d as i64)).collect();
        if want
            .iter()
            .zip(&got)
            .any(|(w, g)| w.as_known().is_some() && w != g)
            || want.len() != got.len()
        {
            return Err(ctx.err(format!(
                "spatial = 0 needs parameters shaped like X {} without N, got {shape:?}",
                x.shape_string()
            )));
        }
    }
    let n = vals[0].len();
    let mut a = Vec::with_capacity(n);
    let mut b = Vec::with_capacity(n);
    for (((scale, bias), mean), var) in vals[0].iter().zip(&vals[1]).zip(&vals[2]).zip(&vals[3]) {
        let ai = scale / (var + eps).sqrt();
        a.push(ai);
        b.push(bias - mean * ai);
    }
    let host = (spatial && x.dtype == DType::F32).then(|| {
        (
            a.iter().map(|&v| v as f32).collect(),
            b.iter().map(|&v| v as f32).collect(),
        )
    });
    let bshape: Vec<usize> = std::iter::once(1).chain(shape.iter().copied()).collect();
    let to_t = |v: Vec<f64>| {
        Tensor::from_vec(v, bshape.as_slice(), &Device::Cpu)
            .and_then(|t| t.to_dtype(x.dtype))
            .and_then(|t| t.to_device(ctx.device))
            .map_err(|e| ctx.err(format!("folding the parameters: {e}")))
    };
    let kernel = BatchNormKernel {
        a: to_t(a)?,
        b: to_t(b)?,
        host,
        act: None,
        rank: x.rank(),
        force_candle: false,
    };
    Ok(Some((kernel, vec![out])))
}

impl BatchNormKernel {
    /// The parameters shaped to broadcast against an input of `rank`.
    fn shaped(&self, t: &Tensor, rank: usize) -> candle_core::Result<Tensor> {
        let mut dims = t.dims().to_vec();
        if dims.len() > rank {
            kernel_bail!("input rank {rank} is too small for parameters {dims:?}");
        }
        dims.resize(rank, 1);
        t.reshape(dims)
    }

    fn run_host(&self, x: &Tensor, a: &[f32], b: &[f32]) -> candle_core::Result<Tensor> {
        let x = x.contiguous()?;
        let dims = x.dims().to_vec();
        let c = dims[1];
        if c != a.len() {
            kernel_bail!("input {dims:?} has {c} channels, the parameters {}", a.len());
        }
        let plane: usize = dims[2..].iter().product();
        let mut out = vec![0f32; x.elem_count()];
        with_contiguous_f32(&x, |xs| {
            for (idx, (src, dst)) in xs
                .chunks_exact(plane.max(1))
                .zip(out.chunks_exact_mut(plane.max(1)))
                .enumerate()
            {
                let (ac, bc) = (a[idx % c], b[idx % c]);
                for (d, &s) in dst.iter_mut().zip(src) {
                    *d = s * ac + bc;
                }
                if let Some(act) = self.act {
                    act.apply_slice(dst);
                }
            }
        })?;
        Tensor::from_vec(out, dims, &Device::Cpu)
    }
}

impl Kernel for BatchNormKernel {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        if x.rank() < 2 {
            kernel_bail!("expects an input of rank 2 or more, got {:?}", x.dims());
        }
        if let (Some((a, b)), false, true) = (&self.host, self.force_candle, is_cpu_f32(x)) {
            if x.dim(1)? == a.len() {
                return Ok(vec![self.run_host(x, a, b)?]);
            }
        }
        let a = self.shaped(&self.a, x.rank())?.to_device(x.device())?;
        let b = self.shaped(&self.b, x.rank())?.to_device(x.device())?;
        let mut y = x.broadcast_mul(&a)?.broadcast_add(&b)?;
        if let Some(act) = self.act {
            y = act.apply(&y)?;
        }
        Ok(vec![y])
    }

    fn label(&self) -> String {
        match self.act {
            Some(a) => format!("BatchNormalization+{}", a.name()),
            None => "BatchNormalization".to_string(),
        }
    }

    fn absorb(&mut self, what: Absorb) -> bool {
        match what {
            Absorb::Bias(b) => self.fuse_bias(b),
            Absorb::Activation(a) => self.fuse_activation(a),
            _ => false,
        }
    }
}

impl BatchNormKernel {
    pub(crate) fn fuse_bias(&mut self, bias: &Tensor) -> bool {
        // After an activation the add no longer commutes into the affine.
        if self.act.is_some() {
            return false;
        }
        let Some(rank) = self.rank else { return false };
        let c = self.a.dims()[1];
        let dims = bias.dims();
        // Broadcastable per channel: [.., C, 1, ..] aligned at axis 1, or a
        // scalar.
        let per_channel = dims.len() <= rank && {
            let lead = rank - dims.len();
            dims.iter()
                .enumerate()
                .all(|(i, &d)| d == 1 || (i + lead == 1 && d == c))
        };
        if !per_channel {
            return false;
        }
        let fused = (|| -> candle_core::Result<(Tensor, Vec<f64>)> {
            let v = bias
                .flatten_all()?
                .to_dtype(DType::F64)?
                .to_device(&Device::Cpu)?
                .to_vec1::<f64>()?;
            let mut shape = vec![1usize; self.b.rank()];
            shape[1] = v.len();
            let add = Tensor::from_vec(v.clone(), shape, &Device::Cpu)?
                .to_dtype(self.b.dtype())?
                .to_device(self.b.device())?;
            Ok((self.b.broadcast_add(&add)?, v))
        })();
        match fused {
            Ok((b, v)) => {
                if let Some((_, hb)) = &mut self.host {
                    for (i, x) in hb.iter_mut().enumerate() {
                        *x += v[if v.len() == 1 { 0 } else { i }] as f32;
                    }
                }
                self.b = b;
                true
            }
            Err(_) => false,
        }
    }
    pub(crate) fn fuse_activation(&mut self, act: Activation) -> bool {
        if self.act.is_some() {
            return false;
        }
        self.act = Some(act);
        true
    }
}

/// BatchNormalization whose parameters are computed at run time.
#[derive(Debug)]
struct DynamicBatchNorm {
    eps: f64,
}

impl Kernel for DynamicBatchNorm {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        let rank = x.rank();
        let shaped = |t: &Tensor| -> candle_core::Result<Tensor> {
            let mut dims = vec![1];
            dims.extend_from_slice(t.dims());
            if dims.len() > rank {
                kernel_bail!("parameters {:?} do not fit input {:?}", t.dims(), x.dims());
            }
            dims.resize(rank, 1);
            t.to_dtype(x.dtype())?.reshape(dims)
        };
        let (scale, bias, mean, var) = (
            shaped(&inputs[1])?,
            shaped(&inputs[2])?,
            shaped(&inputs[3])?,
            shaped(&inputs[4])?,
        );
        let a = scale.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        let y = x.broadcast_sub(&mean)?.broadcast_mul(&a)?.broadcast_add(&bias)?;
        Ok(vec![y])
    }
}

fn build_dynamic(ctx: &BuildCtx) -> Result<Built> {
    let (eps, _spatial, out) = check(ctx)?;
    Ok(Built::kernel(
        DynamicBatchNorm { eps },
        vec![0, 1, 2, 3, 4],
        vec![out],
    ))
}

#[cfg(test)]
mod tests {
    use super::super::test_util::*;
    use super::*;

    fn params() -> [Tensor; 4] {
        [
            tensor(&[1., 2.], &[2]),
            tensor(&[0., 1.], &[2]),
            tensor(&[1., 2.], &[2]),
            tensor(&[1., 4.], &[2]),
        ]
    }

    fn facts(x: &Tensor, p: &[Tensor], constant: bool) -> Vec<Option<Fact>> {
        let mut f = vec![rt(x)];
        f.extend(p.iter().map(|t| if constant { cst(t) } else { rt(t) }));
        f
    }

    #[test]
    fn folded_affine() {
        let x = tensor(&[1., 2., 3., 4.], &[1, 2, 1, 2]);
        let p = params();
        let mut all = vec![x.clone()];
        all.extend(p.iter().cloned());
        let built = build_node(
            "BatchNormalization",
            15,
            vec![float("epsilon", 0.0)],
            &facts(&x, &p, true),
        )
        .unwrap();
        let Built::Kernel { inputs, .. } = &built else {
            panic!()
        };
        assert_eq!(inputs, &vec![0]);
        let (y, f) = run(&built, &all);
        // ch0: (x - 1) / 1 * 1 + 0; ch1: (x - 2) / 2 * 2 + 1.
        assert_values(&y[0], &[1, 2, 1, 2], &[0., 1., 2., 3.]);
        assert_eq!(f[0].shape, Some(known(&[1, 2, 1, 2])));
        // Default epsilon 1e-5, run-time parameters, old opsets: all agree.
        let want = run(
            &build_node("BatchNormalization", 15, vec![], &facts(&x, &p, true)).unwrap(),
            &all,
        )
        .0;
        for (opset, constant) in [(15, false), (9, true), (7, true), (6, true), (1, true)] {
            let attrs = if opset < 7 {
                vec![int("is_test", 1)]
            } else {
                vec![]
            };
            let built = build_node("BatchNormalization", opset, attrs, &facts(&x, &p, constant)).unwrap();
            assert_close(
                &run(&built, &all).0[0],
                &want[0],
                1e-6,
                &format!("opset {opset} const {constant}"),
            );
        }
        assert!((values(&want[0])[1] - 1.0 / (1.0f32 + 1e-5).sqrt()).abs() < 1e-6);
    }

    #[test]
    fn host_and_candle_paths_agree() {
        let x = random(&[3, 4, 5, 6], 1);
        let p = [
            random(&[4], 2),
            random(&[4], 3),
            random(&[4], 4),
            (random(&[4], 5).abs().unwrap() + 0.1).unwrap(),
        ];
        for (x, bias) in [
            (x.clone(), random(&[1, 4, 1, 1], 6)),
            (x.flatten_from(2).unwrap(), random(&[4, 1], 7)),
            (random(&[5, 4], 8), random(&[4], 9)),
        ] {
            let (mut k, _) = with_ctx("BatchNormalization", 15, vec![], &facts(&x, &p, true), 1, |ctx| {
                build_kernel(ctx)
            })
            .unwrap()
            .unwrap();
            let mut all = vec![x.clone()];
            all.extend(p.iter().cloned());
            let dynamic = run(
                &build_node("BatchNormalization", 15, vec![], &facts(&x, &p, false)).unwrap(),
                &all,
            )
            .0;
            let host = run1(&k, &x);
            assert_close(&host, &dynamic[0], 1e-5, "host vs dynamic");
            let want = host.broadcast_add(&bias).unwrap().relu().unwrap();
            assert!(k.fuse_bias(&bias), "{:?} onto {:?}", bias.dims(), x.dims());
            assert!(k.fuse_activation(Activation::Relu));
            assert!(!k.fuse_bias(&bias));
            assert_close(&run1(&k, &x), &want, 1e-5, "host fused");
            k.force_candle = true;
            assert_close(&run1(&k, &x), &want, 1e-5, "candle fused");
        }
    }

    #[test]
    fn spatial_zero_and_errors() {
        // opset 7, spatial = 0: parameters per (channel, position).
        let x = tensor(&[1., 2., 3., 4.], &[1, 2, 2]);
        let p = [
            tensor(&[1., 1., 2., 2.], &[2, 2]),
            tensor(&[0., 0., 1., 1.], &[2, 2]),
            tensor(&[1., 0., 2., 0.], &[2, 2]),
            tensor(&[1., 1., 4., 4.], &[2, 2]),
        ];
        let mut all = vec![x.clone()];
        all.extend(p.iter().cloned());
        let attrs = || vec![int("spatial", 0), float("epsilon", 0.0)];
        let (y, _) = run(
            &build_node("BatchNormalization", 7, attrs(), &facts(&x, &p, true)).unwrap(),
            &all,
        );
        assert_values(&y[0], &[1, 2, 2], &[0., 2., 2., 5.]);
        let (y, _) = run(
            &build_node("BatchNormalization", 7, attrs(), &facts(&x, &p, false)).unwrap(),
            &all,
        );
        assert_values(&y[0], &[1, 2, 2], &[0., 2., 2., 5.]);

        let x = random(&[1, 2, 3, 3], 1);
        let p = params();
        let e = build_node(
            "BatchNormalization",
            14,
            vec![int("training_mode", 1)],
            &facts(&x, &p, true),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("training_mode"), "{e}");
        let e = with_ctx("BatchNormalization", 9, vec![], &facts(&x, &p, true), 5, |ctx| {
            build(ctx).err()
        })
        .unwrap()
        .to_string();
        assert!(e.contains("only Y"), "{e}");
        let x3 = random(&[1, 3, 3, 3], 1);
        let e = build_node("BatchNormalization", 15, vec![], &facts(&x3, &p, true))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("one value per channel"), "{e}");
    }
}
