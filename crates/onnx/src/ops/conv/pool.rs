//! `MaxPool` (opsets 1, 8, 10, 11, 12, 22), `AveragePool` (1, 7, 10, 11,
//! 19, 22), 1-D and 2-D, and `GlobalAveragePool` / `GlobalMaxPool` (1, 22)
//! of any spatial rank.
//!
//! Attributes introduced by later opsets (count_include_pad at 7,
//! ceil_mode at 10, dilations at 10 / 19) are simply absent in older models,
//! and their defaults give the older semantics.
//!
//! Padding never contributes to a max; AveragePool divides by the taps
//! inside the input (count_include_pad = 0) or inside the padded input
//! (count_include_pad = 1; taps beyond the end padding, which ceil_mode can
//! create, never count), as onnxruntime and PyTorch do.

use candle_core::{DType, Device, Tensor};

use super::super::{BuildCtx, Built, Kernel, RunCtx};
use super::geometry::{out_dims, parse_window};
use super::is_float;
use crate::fact::{Dim, Fact};
use legible_core::engine::conv::{Axis, Window};
use legible_core::engine::host::{is_cpu_f32, with_contiguous_f32};
use legible_core::error::Result;

#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum PoolKind {
    Max,
    Avg { count_include_pad: bool },
}

#[derive(Debug)]
pub(super) struct PoolKernel {
    kind: PoolKind,
    window: Window,
    /// Tests: take the candle path even where the host path applies.
    pub(super) force_candle: bool,
}

pub(super) fn build_max(ctx: &BuildCtx) -> Result<Built> {
    let (k, outputs) = build_kernel(ctx)?;
    Ok(Built::kernel(k, vec![0], outputs))
}

pub(super) fn build_avg(ctx: &BuildCtx) -> Result<Built> {
    build_max(ctx)
}

pub(super) fn build_kernel(ctx: &BuildCtx) -> Result<(PoolKernel, Vec<Fact>)> {
    let x = ctx.input(0)?;
    let kind = if ctx.op == "MaxPool" {
        if ctx.n_outputs > 1 {
            return Err(ctx.err(
                "MaxPool's second output (Indices) is not supported; only the pooled values Y can be computed",
            ));
        }
        PoolKind::Max
    } else {
        if !is_float(x.dtype) {
            return Err(ctx.err(format!("expects a float input, got {:?}", x.dtype)));
        }
        PoolKind::Avg {
            count_include_pad: ctx.attrs.int_or("count_include_pad", 0)? != 0,
        }
    };
    let kernel = ctx
        .attrs
        .ints("kernel_shape")?
        .ok_or_else(|| ctx.err("attribute 'kernel_shape' is required"))?;
    if kernel.iter().any(|&k| k < 1) {
        return Err(ctx.err(format!("kernel_shape {kernel:?} must be positive")));
    }
    let kernel: Vec<usize> = kernel.iter().map(|&k| k as usize).collect();
    let spatial = kernel.len();
    if let Some(r) = x.rank() {
        if r != spatial + 2 {
            return Err(ctx.err(format!(
                "X {} does not match kernel_shape {kernel:?} (expected rank {})",
                x.shape_string(),
                spatial + 2
            )));
        }
    }
    if spatial == 3 {
        return Err(ctx.err("3-D pooling (rank-5 input) is not supported; only 1-D and 2-D"));
    }
    let window = parse_window(ctx, spatial, &kernel, true)?;
    if !window.pads_below_extent() {
        return Err(ctx.err(format!(
            "pads {:?} must be smaller than the kernel {kernel:?} (a window would lie entirely in the padding)",
            ctx.attrs.ints("pads")?.unwrap_or_default()
        )));
    }
    let out = match x.shape.as_deref() {
        Some(s) => {
            let mut o = vec![s[0], s[1]];
            o.extend(
                out_dims(&window, &s[2..]).map_err(|e| ctx.err(format!("X {}: {e}", x.shape_string())))?,
            );
            o
        }
        None => vec![Dim::Unknown; spatial + 2],
    };
    Ok((
        PoolKernel {
            kind,
            window,
            force_candle: false,
        },
        vec![Fact::new(x.dtype, out)],
    ))
}

fn msg(s: impl Into<String>) -> candle_core::Error {
    candle_core::Error::Msg(s.into())
}

impl Kernel for PoolKernel {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        if x.rank() != self.window.rank + 2 {
            return Err(msg(format!(
                "expects a rank-{} input, got {:?}",
                self.window.rank + 2,
                x.dims()
            )));
        }
        let one_d = self.window.rank == 1;
        let x4 = if one_d { x.unsqueeze(2)? } else { x.clone() };
        let (_, _, h, w) = x4.dims4()?;
        let axes = self.window.axes(h, w).map_err(msg)?;
        let dilated = axes.iter().any(|a| a.dilation != 1);
        let y = if !self.force_candle && is_cpu_f32(&x4) {
            self.run_host(&x4, &axes)?
        } else if dilated {
            // candle's pools have no dilation: compute on the host.
            let host = x4.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
            self.run_host(&host, &axes)?
                .to_dtype(x.dtype())?
                .to_device(x.device())?
        } else {
            self.run_candle(&x4, &axes)?
        };
        Ok(vec![if one_d { y.squeeze(2)? } else { y }])
    }

    fn label(&self) -> String {
        let name = match self.kind {
            PoolKind::Max => "MaxPool",
            PoolKind::Avg { .. } => "AveragePool",
        };
        format!("{name}({})", self.window.describe())
    }
}

impl PoolKernel {
    fn run_host(&self, x: &Tensor, [ah, aw]: &[Axis; 2]) -> candle_core::Result<Tensor> {
        let x = x.contiguous()?;
        let (n, c, h, w) = x.dims4()?;
        let (oh, ow) = (ah.out, aw.out);
        let taps_h: Vec<(usize, usize)> = (0..oh).map(|o| ah.valid_taps(o)).collect();
        let taps_w: Vec<(usize, usize)> = (0..ow).map(|o| aw.valid_taps(o)).collect();
        let mut out = vec![0f32; n * c * oh * ow];
        let kind = self.kind;
        // Per-output reciprocal divisors (AveragePool).
        let inv: Vec<f32> = match kind {
            PoolKind::Max => Vec::new(),
            PoolKind::Avg { count_include_pad } => {
                let count = |a: &Axis, t: &[(usize, usize)], o: usize| {
                    if count_include_pad {
                        a.taps_in_padded(o)
                    } else {
                        t[o].1 - t[o].0
                    }
                };
                let mut v = Vec::with_capacity(oh * ow);
                for i in 0..oh {
                    for j in 0..ow {
                        let d = count(ah, &taps_h, i) * count(aw, &taps_w, j);
                        v.push(if d == 0 { f32::NAN } else { 1.0 / d as f32 });
                    }
                }
                v
            }
        };
        with_contiguous_f32(&x, |xs| {
            for (plane, dst) in xs.chunks_exact(h * w).zip(out.chunks_exact_mut(oh * ow)) {
                for i in 0..oh {
                    let (kh_lo, kh_hi) = taps_h[i];
                    let row0 = (i * ah.stride) as isize - ah.pad_begin as isize;
                    for j in 0..ow {
                        let (kw_lo, kw_hi) = taps_w[j];
                        let col0 = (j * aw.stride) as isize - aw.pad_begin as isize;
                        let mut acc = match kind {
                            PoolKind::Max => f32::NEG_INFINITY,
                            PoolKind::Avg { .. } => 0.0,
                        };
                        for ki in kh_lo..kh_hi {
                            let r = (row0 + (ki * ah.dilation) as isize) as usize;
                            let line = &plane[r * w..][..w];
                            for kj in kw_lo..kw_hi {
                                let v = line[(col0 + (kj * aw.dilation) as isize) as usize];
                                match kind {
                                    PoolKind::Max => {
                                        if v > acc || v.is_nan() {
                                            acc = v
                                        }
                                    }
                                    PoolKind::Avg { .. } => acc += v,
                                }
                            }
                        }
                        dst[i * ow + j] = match kind {
                            PoolKind::Max => acc,
                            PoolKind::Avg { .. } => acc * inv[i * ow + j],
                        };
                    }
                }
            }
        })?;
        Tensor::from_vec(out, (n, c, oh, ow), &Device::Cpu)
    }

    fn run_candle(&self, x: &Tensor, [ah, aw]: &[Axis; 2]) -> candle_core::Result<Tensor> {
        let (eh, ew) = (ah.needed_end(), aw.needed_end());
        let k = (ah.kernel, aw.kernel);
        let s = (ah.stride, aw.stride);
        let y = match self.kind {
            PoolKind::Max => {
                // With dilation 1 and pads below the kernel, every window
                // holds the edge element a replicated pad copies, so edge
                // padding never changes a max.
                x.pad_with_same(2, ah.pad_begin, eh)?
                    .pad_with_same(3, aw.pad_begin, ew)?
                    .max_pool2d_with_stride(k, s)?
            }
            PoolKind::Avg { count_include_pad } => {
                let y = x
                    .pad_with_zeros(2, ah.pad_begin, eh)?
                    .pad_with_zeros(3, aw.pad_begin, ew)?
                    .avg_pool2d_with_stride(k, s)?;
                // avg_pool2d divided by kh*kw: rescale where fewer taps count.
                let count = |a: &Axis, o: usize| {
                    if count_include_pad {
                        a.taps_in_padded(o)
                    } else {
                        let (lo, hi) = a.valid_taps(o);
                        hi - lo
                    }
                };
                let full = (ah.kernel * aw.kernel) as f64;
                let mut factor = Vec::with_capacity(ah.out * aw.out);
                for i in 0..ah.out {
                    for j in 0..aw.out {
                        let d = (count(ah, i) * count(aw, j)) as f64;
                        factor.push(if d == 0.0 { f64::NAN } else { full / d });
                    }
                }
                let y = y.narrow(2, 0, ah.out)?.narrow(3, 0, aw.out)?;
                if factor.iter().all(|&f| f == 1.0) {
                    y
                } else {
                    let f = Tensor::from_vec(factor, (ah.out, aw.out), y.device())?.to_dtype(y.dtype())?;
                    y.broadcast_mul(&f)?
                }
            }
        };
        y.narrow(2, 0, ah.out)?.narrow(3, 0, aw.out)
    }
}

/// GlobalAveragePool / GlobalMaxPool: reduce every spatial axis, keeping
/// them as size 1.
#[derive(Debug)]
struct GlobalPool {
    max: bool,
}

impl Kernel for GlobalPool {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        let dims = x.dims();
        if dims.len() < 3 {
            return Err(msg(format!("expects an input of rank 3 or more, got {dims:?}")));
        }
        let flat = x.flatten_from(2)?;
        let y = if self.max {
            flat.max_keepdim(2)?
        } else {
            flat.mean_keepdim(2)?
        };
        let mut shape = vec![dims[0], dims[1]];
        shape.extend(std::iter::repeat_n(1, dims.len() - 2));
        Ok(vec![y.reshape(shape)?])
    }

    fn label(&self) -> String {
        if self.max {
            "GlobalMaxPool"
        } else {
            "GlobalAveragePool"
        }
        .to_string()
    }
}

pub(super) fn build_global(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let max = ctx.op == "GlobalMaxPool";
    if !max && !is_float(x.dtype) {
        return Err(ctx.err(format!("expects a float input, got {:?}", x.dtype)));
    }
    let out = match x.shape.as_deref() {
        Some(s) if s.len() < 3 => {
            return Err(ctx.err(format!(
                "X {} must have rank 3 or more (N, C, spatial...)",
                x.shape_string()
            )))
        }
        Some(s) => {
            let mut o = vec![s[0], s[1]];
            o.extend(std::iter::repeat_n(Dim::known(1), s.len() - 2));
            Fact::new(x.dtype, o)
        }
        None => Fact::unknown_shape(x.dtype),
    };
    Ok(Built::kernel(GlobalPool { max }, vec![0], vec![out]))
}

#[cfg(test)]
mod tests {
    use super::super::test_util::*;
    use super::*;
    use candle_onnx::onnx::AttributeProto;

    fn pool(op: &str, x: &Tensor, attrs: Vec<AttributeProto>) -> (Tensor, Fact) {
        let built = build_node(op, 19, attrs, &[rt(x)]).unwrap();
        let (mut y, mut f) = run(&built, std::slice::from_ref(x));
        (y.remove(0), f.remove(0))
    }

    /// Run through the host path and the candle path; check they agree.
    fn both(op: &str, x: &Tensor, attrs: Vec<AttributeProto>) -> Tensor {
        let (mut k, outs) = with_ctx(op, 19, attrs, &[rt(x)], 1, build_kernel).unwrap();
        let host = run1(&k, x);
        k.force_candle = true;
        let slow = run1(&k, x);
        assert_close(&slow, &host, 1e-5, &format!("{} candle vs host", k.label()));
        assert_eq!(outs[0].shape, Some(known(host.dims())), "{}", k.label());
        host
    }

    #[test]
    fn max_pool_basic() {
        let (y, f) = pool(
            "MaxPool",
            &iota(&[1, 1, 4, 4]),
            vec![ints("kernel_shape", &[2, 2]), ints("strides", &[2, 2])],
        );
        assert_values(&y, &[1, 1, 2, 2], &[5., 7., 13., 15.]);
        assert_eq!(f.shape, Some(known(&[1, 1, 2, 2])));
        // Padding never wins a max, even over negative values.
        let x = (iota(&[1, 1, 3, 3]) - 100.0).unwrap();
        let y = both(
            "MaxPool",
            &x,
            vec![ints("kernel_shape", &[2, 2]), ints("pads", &[1, 1, 1, 1])],
        );
        assert_values(
            &y,
            &[1, 1, 4, 4],
            &[
                -100., -99., -98., -98., -97., -96., -95., -95., -94., -93., -92., -92., -94., -93., -92.,
                -92.,
            ],
        );
    }

    #[test]
    fn max_pool_ceil_mode() {
        let x = iota(&[1, 1, 4, 4]);
        let attrs = |ceil| {
            vec![
                ints("kernel_shape", &[3, 3]),
                ints("strides", &[2, 2]),
                int("ceil_mode", ceil),
            ]
        };
        assert_values(&both("MaxPool", &x, attrs(0)), &[1, 1, 1, 1], &[10.]);
        assert_values(
            &both("MaxPool", &x, attrs(1)),
            &[1, 1, 2, 2],
            &[10., 11., 14., 15.],
        );
        // The last window would start in the end padding: dropped.
        let x = tensor(&[1., 2., 3., 4.], &[1, 1, 4]);
        let y = both(
            "MaxPool",
            &x,
            vec![
                ints("kernel_shape", &[2]),
                ints("strides", &[2]),
                ints("pads", &[0, 1]),
                int("ceil_mode", 1),
            ],
        );
        assert_values(&y, &[1, 1, 2], &[2., 4.]);
    }

    #[test]
    fn max_pool_same_and_dilation() {
        // onnx backend test maxpool_2d_precomputed_same_upper.
        let x = (iota(&[1, 1, 5, 5]) + 1.0).unwrap();
        let y = both(
            "MaxPool",
            &x,
            vec![
                ints("kernel_shape", &[3, 3]),
                ints("strides", &[2, 2]),
                string("auto_pad", "SAME_UPPER"),
            ],
        );
        assert_values(&y, &[1, 1, 3, 3], &[7., 9., 10., 17., 19., 20., 22., 24., 25.]);
        // maxpool_2d_dilations: 4x4, kernel 2, dilation 2 -> 2x2.
        let x = (iota(&[1, 1, 4, 4]) + 1.0).unwrap();
        let y = both(
            "MaxPool",
            &x,
            vec![ints("kernel_shape", &[2, 2]), ints("dilations", &[2, 2])],
        );
        assert_values(&y, &[1, 1, 2, 2], &[11., 12., 15., 16.]);
    }

    #[test]
    fn average_pool_count_include_pad() {
        let x = (iota(&[1, 1, 3, 3]) + 1.0).unwrap();
        let attrs = |inc| {
            vec![
                ints("kernel_shape", &[3, 3]),
                ints("pads", &[1, 1, 1, 1]),
                int("count_include_pad", inc),
            ]
        };
        let y = both("AveragePool", &x, attrs(0));
        assert_values(&y, &[1, 1, 3, 3], &[3., 3.5, 4., 4.5, 5., 5.5, 6., 6.5, 7.]);
        let y = both("AveragePool", &x, attrs(1));
        let want: Vec<f32> = [12., 21., 16., 27., 45., 33., 24., 39., 28.]
            .iter()
            .map(|v| v / 9.0)
            .collect();
        assert_values(&y, &[1, 1, 3, 3], &want);
    }

    #[test]
    fn average_pool_ceil_mode() {
        // onnx backend test averagepool_2d_ceil.
        let x = (iota(&[1, 1, 4, 4]) + 1.0).unwrap();
        let attrs = |inc| {
            vec![
                ints("kernel_shape", &[3, 3]),
                ints("strides", &[2, 2]),
                int("ceil_mode", 1),
                int("count_include_pad", inc),
            ]
        };
        assert_values(
            &both("AveragePool", &x, attrs(0)),
            &[1, 1, 2, 2],
            &[6., 7.5, 12., 13.5],
        );
        // Taps beyond the (zero) end padding never count, even with
        // count_include_pad: same result.
        assert_values(
            &both("AveragePool", &x, attrs(1)),
            &[1, 1, 2, 2],
            &[6., 7.5, 12., 13.5],
        );
        // With pads 1, count_include_pad counts the padding only.
        let y = both(
            "AveragePool",
            &x,
            vec![
                ints("kernel_shape", &[2, 2]),
                ints("strides", &[2, 2]),
                ints("pads", &[1, 1, 1, 1]),
                int("count_include_pad", 1),
            ],
        );
        assert_values(
            &y,
            &[1, 1, 3, 3],
            &[0.25, 1.25, 1.0, 3.5, 8.5, 5.0, 3.25, 7.25, 4.0],
        );
    }

    #[test]
    fn pools_agree_on_random_data() {
        let x = random(&[2, 3, 11, 9], 5);
        for op in ["MaxPool", "AveragePool"] {
            for ceil in [0, 1] {
                for inc in [0, 1] {
                    for (k, s, p) in [
                        ([3, 3], [2, 2], [1, 1, 1, 1]),
                        ([2, 3], [1, 2], [0, 1, 1, 2]),
                        ([3, 2], [3, 3], [0, 0, 2, 1]),
                    ] {
                        both(
                            op,
                            &x,
                            vec![
                                ints("kernel_shape", &k),
                                ints("strides", &s),
                                ints("pads", &p),
                                int("ceil_mode", ceil),
                                int("count_include_pad", inc),
                            ],
                        );
                    }
                }
            }
            for pad in ["SAME_UPPER", "SAME_LOWER", "VALID"] {
                both(
                    op,
                    &x,
                    vec![
                        ints("kernel_shape", &[3, 3]),
                        ints("strides", &[2, 2]),
                        string("auto_pad", pad),
                    ],
                );
            }
            both(
                op,
                &random(&[2, 3, 10], 6),
                vec![
                    ints("kernel_shape", &[3]),
                    ints("strides", &[2]),
                    ints("pads", &[1, 1]),
                ],
            );
        }
    }

    #[test]
    fn global_pools() {
        let x = tensor(&[1., 2., 3., 4., -1., -2., -3., -6.], &[1, 2, 2, 2]);
        let (y, f) = pool("GlobalAveragePool", &x, vec![]);
        assert_values(&y, &[1, 2, 1, 1], &[2.5, -3.]);
        assert_eq!(f.shape, Some(known(&[1, 2, 1, 1])));
        let (y, _) = pool("GlobalMaxPool", &x, vec![]);
        assert_values(&y, &[1, 2, 1, 1], &[4., -1.]);
        let (y, _) = pool(
            "GlobalAveragePool",
            &tensor(&[1., 2., 3., 4.], &[2, 1, 2]),
            vec![],
        );
        assert_values(&y, &[2, 1, 1], &[1.5, 3.5]);
        let f = Fact::new(
            DType::F32,
            vec![Dim::batch(), Dim::known(8), Dim::known(7), Dim::known(7)],
        );
        let Built::Kernel { outputs, .. } = build_node("GlobalMaxPool", 1, vec![], &[Some(f)]).unwrap()
        else {
            panic!()
        };
        assert_eq!(
            outputs[0].shape,
            Some(vec![Dim::batch(), Dim::known(8), Dim::known(1), Dim::known(1)])
        );
    }

    #[test]
    fn symbolic_batch_and_errors() {
        let f = Fact::new(
            DType::F32,
            vec![Dim::batch(), Dim::known(3), Dim::known(9), Dim::Unknown],
        );
        let built = build_node(
            "MaxPool",
            12,
            vec![ints("kernel_shape", &[3, 3]), ints("strides", &[2, 2])],
            &[Some(f.clone())],
        )
        .unwrap();
        let Built::Kernel { outputs, .. } = &built else {
            panic!()
        };
        assert_eq!(
            outputs[0].shape,
            Some(vec![Dim::batch(), Dim::known(3), Dim::known(4), Dim::Unknown])
        );
        let (y, _) = run(&built, &[random(&[2, 3, 9, 6], 1)]);
        assert_eq!(y[0].dims(), &[2, 3, 4, 2]);

        let e = with_ctx(
            "MaxPool",
            12,
            vec![ints("kernel_shape", &[2, 2])],
            &[Some(f.clone())],
            2,
            |ctx| build_kernel(ctx).err(),
        )
        .unwrap()
        .to_string();
        assert!(e.contains("Indices"), "{e}");
        let e = build_node("AveragePool", 11, vec![], &[Some(f.clone())])
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("kernel_shape"), "{e}");
        let e = build_node(
            "MaxPool",
            11,
            vec![ints("kernel_shape", &[2, 2]), ints("pads", &[2, 0, 0, 0])],
            &[Some(f)],
        )
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("smaller than the kernel"), "{e}");
    }

    #[test]
    fn integer_max_pool_and_f64_average() {
        let x = Tensor::new(&[[[1i64, 5, 2, 7, 3]]], &Device::Cpu).unwrap();
        let (y, _) = pool(
            "MaxPool",
            &x,
            vec![
                ints("kernel_shape", &[2]),
                ints("strides", &[2]),
                int("ceil_mode", 1),
            ],
        );
        assert_eq!(y.to_vec3::<i64>().unwrap(), vec![vec![vec![5, 7, 3]]]);
        let x = random(&[1, 2, 5, 5], 9);
        let attrs = || vec![ints("kernel_shape", &[3, 3]), ints("pads", &[1, 1, 1, 1])];
        let (y64, _) = pool("AveragePool", &x.to_dtype(DType::F64).unwrap(), attrs());
        let (y32, _) = pool("AveragePool", &x, attrs());
        assert_eq!(y64.dtype(), DType::F64);
        assert_close(&y64, &y32, 1e-6, "f64 vs f32");
    }
}
