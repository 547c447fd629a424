//! MatMul and Gemm. A multiplication by a constant matrix becomes one
//! `Linear` kernel (`act(x W + b)`, W pre-transposed and pre-scaled at load
//! time) which absorbs a following bias Add and activation; on the host it
//! is the packed dense kernel (`engine::dense`), or a vectorised GEMV for
//! one row of a small layer, into the output buffer, with bias and
//! activation applied in the same pass.

use candle_core::{DType, Tensor};

use super::activation::Activation;
use super::{broadcast_shapes, Absorb, BuildCtx, Built, Kernel, KernelInfo, Registry, RunCtx};
use crate::error::Result;
use crate::fact::{Dim, Fact};
use legible_core::engine::dense::{self, DenseLayer, Input, Output, PackedDense};
use legible_core::engine::gemv::gemv_row;
use legible_core::engine::host;

/// `act(x · W + b)` over the last axis of `x`, W: [K, M].
#[derive(Debug)]
pub struct Linear {
    k: usize,
    m: usize,
    weight: Tensor,
    /// Host copy of W, row-major [K, M], for the fast path.
    weight_host: Option<Vec<f32>>,
    bias: Option<Tensor>,
    bias_host: Option<Vec<f32>>,
    act: Option<Activation>,
    /// Gemm's transA: the input is [K, N].
    trans_a: bool,
    /// The host weights packed for `PackedDense`, built on the first call
    /// with more than a few rows (after fusion has settled bias and
    /// activation).
    packed: std::sync::OnceLock<PackedDense>,
}

impl Linear {
    /// `weight` is [K, M]; it is made contiguous and, on the host, copied
    /// once for the fast path.
    pub fn new(weight: Tensor, trans_a: bool) -> candle_core::Result<Self> {
        let weight = weight.to_dtype(DType::F32)?.contiguous()?;
        let (k, m) = weight.dims2()?;
        let weight_host = if host::is_host(weight.device()) {
            Some(host::to_f32_vec(&weight)?)
        } else {
            None
        };
        Ok(Linear {
            k,
            m,
            weight,
            weight_host,
            bias: None,
            bias_host: None,
            act: None,
            trans_a,
            packed: std::sync::OnceLock::new(),
        })
    }

    fn set_bias(&mut self, bias: &Tensor) -> candle_core::Result<bool> {
        // Accept a bias that broadcasts along the last axis only: [M],
        // [1, M], [1, 1, M], or a scalar.
        let dims = bias.dims();
        let n: usize = dims.iter().product();
        let along_last = dims.last().map(|&d| d == self.m).unwrap_or(false) && n == self.m;
        if !(along_last || n == 1) {
            return Ok(false);
        }
        let b = bias
            .to_dtype(DType::F32)?
            .flatten_all()?
            .broadcast_as(self.m)?
            .contiguous()?;
        let b = match &self.bias {
            Some(old) => (old + b)?,
            None => b,
        };
        self.bias_host = if self.weight_host.is_some() {
            Some(host::to_f32_vec(&b)?)
        } else {
            None
        };
        self.bias = Some(b.to_device(self.weight.device())?);
        Ok(true)
    }

    fn run_host(&self, x: &[f32], rows: usize, w: &[f32]) -> candle_core::Result<Vec<f32>> {
        let (k, m) = (self.k, self.m);
        // The packed kernel streams the weights once for all rows: from 2
        // rows on (one GEMV pass per row read them `rows` times: the Nature
        // CNN at batch 4 took 1636 against 829 us), and for one row of a
        // layer past 1 MiB (its 3136 x 512: 252 against 226 us). One row of
        // a small layer stays a GEMV (CartPole: 1.6 against 2.0 us). Every
        // SIMD level has the packed kernel, so no `gemm` call is left here.
        if rows > 1 || k * m >= dense::SPLIT_K_FLOATS {
            let packed = match self.packed.get() {
                Some(packed) => packed,
                None => {
                    let packed = PackedDense::new(w.to_vec(), k, m, self.bias_host.as_deref(), self.act)
                        .map_err(candle_core::Error::wrap)?;
                    self.packed.get_or_init(|| packed)
                }
            };
            let mut out = Vec::new();
            packed.run(Input::strided(x, k, rows), Output::vec(&mut out).split_k());
            return Ok(out);
        }
        // One row of a small layer: start from the bias (or zeros), then
        // the GEMV accumulates into it.
        let mut out = match &self.bias_host {
            Some(b) => b.repeat(rows),
            None => vec![0f32; rows * m],
        };
        for (r, row) in out.chunks_exact_mut(m).enumerate() {
            gemv_row(&x[r * k..(r + 1) * k], w, m, row);
        }
        if let Some(act) = &self.act {
            act.apply_slice(&mut out);
        }
        Ok(out)
    }
}

impl Kernel for Linear {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = if self.trans_a {
            inputs[0].t()?
        } else {
            inputs[0].clone()
        };
        let dims = x.dims().to_vec();
        let last = dims.last().copied().unwrap_or(1);
        if last != self.k {
            return Err(candle_core::Error::Msg(format!(
                "inner dimension {last} does not match the weight's {}",
                self.k
            )));
        }
        let mut out_dims = dims[..dims.len().saturating_sub(1)].to_vec();
        out_dims.push(self.m);
        let rows = x.elem_count() / self.k.max(1);
        if let (Some(w), DType::F32) = (&self.weight_host, x.dtype()) {
            let x = x.contiguous()?;
            if let Some(out) = host::with_f32(&x, |xs| self.run_host(xs, rows, w)) {
                return Ok(vec![Tensor::from_vec(out?, out_dims, x.device())?]);
            }
        }
        let mut y = x.reshape((rows, self.k))?.matmul(&self.weight)?;
        if let Some(b) = &self.bias {
            y = y.broadcast_add(b)?;
        }
        if let Some(act) = &self.act {
            y = act.apply(&y)?;
        }
        Ok(vec![y.reshape(out_dims)?])
    }

    fn as_dense(&self) -> Option<DenseLayer> {
        (!self.trans_a).then(|| DenseLayer {
            weight: self.weight.clone(),
            bias: self.bias.clone(),
            activation: self.act,
        })
    }

    fn absorb(&mut self, what: Absorb) -> bool {
        match what {
            Absorb::Bias(b) => self.fuse_bias(b),
            Absorb::Activation(a) => self.fuse_activation(a),
            Absorb::InputScale(s) => self.fuse_input_scale(s),
            _ => false,
        }
    }

    fn info(&self) -> KernelInfo {
        KernelInfo {
            macs_per_output: Some(self.k),
            weight_bytes: self.weight_bytes(),
            ..KernelInfo::default()
        }
    }
}

impl Linear {
    pub(crate) fn fuse_bias(&mut self, bias: &Tensor) -> bool {
        // A bias added after the activation is not ours to absorb.
        self.act.is_none() && self.set_bias(bias).unwrap_or(false)
    }
    pub(crate) fn fuse_activation(&mut self, act: Activation) -> bool {
        if self.act.is_some() {
            return false;
        }
        self.act = Some(act);
        true
    }
    pub(crate) fn fuse_input_scale(&mut self, scale: f32) -> bool {
        // (s x) W + b = x (s W) + b.
        let Ok(w) = &self.weight * scale as f64 else {
            return false;
        };
        if let Some(h) = &mut self.weight_host {
            h.iter_mut().for_each(|v| *v *= scale);
        }
        self.weight = w;
        true
    }
    pub(crate) fn weight_bytes(&self) -> usize {
        self.k * self.m * std::mem::size_of::<f32>()
    }
}

/// Gemm or MatMul with a non-constant right-hand side.
#[derive(Debug)]
struct GeneralMatMul {
    /// Gemm only: transA, transB, alpha, beta, whether C is an input.
    gemm: Option<(bool, bool, f32, f32, bool)>,
}

impl Kernel for GeneralMatMul {
    fn info(&self) -> KernelInfo {
        // a product of two run-time tensors: its work is not known at plan time.
        KernelInfo {
            macs_per_output: None,
            ..KernelInfo::default()
        }
    }

    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let (a, b) = (&inputs[0], &inputs[1]);
        let y = match self.gemm {
            Some((ta, tb, alpha, beta, has_c)) => {
                let a = if ta { a.t()? } else { a.clone() };
                let b = if tb { b.t()? } else { b.clone() };
                let mut y = a.matmul(&b)?;
                if alpha != 1.0 {
                    y = (y * alpha as f64)?;
                }
                if has_c {
                    let c = inputs[2].to_dtype(y.dtype())?;
                    let c = if beta != 1.0 { (c * beta as f64)? } else { c };
                    y = y.broadcast_add(&c)?;
                }
                y
            }
            None => numpy_matmul(a, b)?,
        };
        Ok(vec![y])
    }
}

/// numpy.matmul: 1-D operands are promoted and the added axis removed,
/// batch axes broadcast.
fn numpy_matmul(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let (a1, b1) = (a.rank() == 1, b.rank() == 1);
    let a = if a1 { a.unsqueeze(0)? } else { a.clone() };
    let b = if b1 { b.unsqueeze(1)? } else { b.clone() };
    let mut y = a.broadcast_matmul(&b)?;
    if b1 {
        y = y.squeeze(y.rank() - 1)?;
    }
    if a1 {
        y = y.squeeze(y.rank() - if b1 { 1 } else { 2 })?;
    }
    Ok(y)
}

fn matmul_shape(ctx: &BuildCtx, a: &[Dim], b: &[Dim]) -> Result<Vec<Dim>> {
    if a.is_empty() || b.is_empty() {
        return Err(ctx.err("MatMul operands must have rank >= 1"));
    }
    let a2: Vec<Dim> = if a.len() == 1 {
        vec![Dim::known(1), a[0]]
    } else {
        a.to_vec()
    };
    let b2: Vec<Dim> = if b.len() == 1 {
        vec![b[0], Dim::known(1)]
    } else {
        b.to_vec()
    };
    let (ka, kb) = (a2[a2.len() - 1], b2[b2.len() - 2]);
    if let (Some(x), Some(y)) = (ka.as_known(), kb.as_known()) {
        if x != y {
            return Err(ctx.err(format!(
                "inner dimensions differ: {} x {}",
                crate::fact::shape_string(a),
                crate::fact::shape_string(b)
            )));
        }
    }
    let batch = broadcast_shapes(&a2[..a2.len() - 2], &b2[..b2.len() - 2]).map_err(|e| ctx.err(e))?;
    let mut out = batch;
    if a.len() > 1 {
        out.push(a2[a2.len() - 2]);
    }
    if b.len() > 1 {
        out.push(b2[b2.len() - 1]);
    }
    Ok(out)
}

fn check_float(ctx: &BuildCtx, f: &Fact) -> Result<()> {
    if f.dtype != DType::F32 {
        return Err(ctx.err(format!("only float32 operands are supported, got {:?}", f.dtype)));
    }
    Ok(())
}

fn build_matmul(ctx: &BuildCtx) -> Result<Built> {
    let (a, b) = (ctx.input(0)?, ctx.input(1)?);
    check_float(ctx, a)?;
    check_float(ctx, b)?;
    let out_shape = matmul_shape(ctx, ctx.shape(0)?, ctx.shape(1)?)?;
    let out = Fact::new(DType::F32, out_shape);
    if let (Some(w), true) = (b.as_const(), b.rank() == Some(2)) {
        if a.rank() >= Some(1) {
            let lin = Linear::new(
                w.to_device(ctx.device).map_err(|e| ctx.err(e.to_string()))?,
                false,
            )
            .map_err(|e| ctx.err(e.to_string()))?;
            return Ok(Built::kernel(lin, vec![0], vec![out]));
        }
    }
    Ok(Built::kernel(GeneralMatMul { gemm: None }, vec![0, 1], vec![out]))
}

fn build_gemm(ctx: &BuildCtx) -> Result<Built> {
    let (a, b) = (ctx.input(0)?, ctx.input(1)?);
    check_float(ctx, a)?;
    check_float(ctx, b)?;
    let (sa, sb) = (ctx.shape(0)?, ctx.shape(1)?);
    if sa.len() != 2 || sb.len() != 2 {
        return Err(ctx.err(format!(
            "A and B must be 2-D, got {} and {}",
            crate::fact::shape_string(sa),
            crate::fact::shape_string(sb)
        )));
    }
    let trans_a = ctx.attrs.int_or("transA", 0)? != 0;
    let trans_b = ctx.attrs.int_or("transB", 0)? != 0;
    let alpha = ctx.attrs.float_or("alpha", 1.0)?;
    let beta = ctx.attrs.float_or("beta", 1.0)?;
    let (n, ka) = if trans_a { (sa[1], sa[0]) } else { (sa[0], sa[1]) };
    let (kb, m) = if trans_b { (sb[1], sb[0]) } else { (sb[0], sb[1]) };
    if let (Some(x), Some(y)) = (ka.as_known(), kb.as_known()) {
        if x != y {
            return Err(ctx.err(format!("inner dimensions differ: A gives K={x}, B gives K={y}")));
        }
    }
    let out = Fact::new(DType::F32, vec![n, m]);
    let c = ctx.opt_input(2);
    // Before opset 7 (and up to 11 in practice) C was required; from 11 it
    // is optional. An absent C means no bias.
    if let Some(w) = b.as_const() {
        let err = |e: candle_core::Error| ctx.err(e.to_string());
        let w = w.to_device(ctx.device).map_err(err)?;
        let w = if trans_b { w.t().map_err(err)? } else { w };
        let w = if alpha != 1.0 {
            (w * alpha as f64).map_err(err)?
        } else {
            w
        };
        let mut lin = Linear::new(w, trans_a).map_err(err)?;
        match c {
            None => return Ok(Built::kernel(lin, vec![0], vec![out])),
            Some(c) if beta == 0.0 => {
                let _ = c;
                return Ok(Built::kernel(lin, vec![0], vec![out]));
            }
            Some(c) => {
                if let Some(ct) = c.as_const() {
                    let ct = if beta != 1.0 {
                        (ct * beta as f64).map_err(err)?
                    } else {
                        ct.clone()
                    };
                    if lin.set_bias(&ct).map_err(err)? {
                        return Ok(Built::kernel(lin, vec![0], vec![out]));
                    }
                }
            }
        }
    }
    let has_c = c.is_some() && beta != 0.0;
    let inputs = if has_c { vec![0, 1, 2] } else { vec![0, 1] };
    Ok(Built::kernel(
        GeneralMatMul {
            gemm: Some((trans_a, trans_b, alpha, beta, has_c)),
        },
        inputs,
        vec![out],
    ))
}

/// Register `MatMul` and `Gemm`.
pub(crate) fn register(r: &mut Registry) {
    r.add("MatMul", build_matmul);
    r.add("Gemm", build_gemm);
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn reference(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
        x.matmul(w).unwrap().broadcast_add(b).unwrap().relu().unwrap()
    }

    /// Host GEMV (one row), the packed kernel (many rows), threaded column split
    /// and the candle-op path all compute `relu(x W + b)`.
    #[test]
    fn host_paths_match_candle() {
        legible_core::engine::threads::set_max_threads(2);
        for (rows, k, m) in [
            (1, 4, 120),
            (3, 120, 84),
            (1, 3136, 512),
            (4, 3136, 512),
            (9, 1000, 300),
            (7, 5, 3),
            (64, 84, 2),
            (1, 1, 1),
        ] {
            let x = Tensor::randn(0f32, 1.0, (rows, k), &Device::Cpu).unwrap();
            let w = Tensor::randn(0f32, 1.0, (k, m), &Device::Cpu).unwrap();
            let b = Tensor::randn(0f32, 1.0, m, &Device::Cpu).unwrap();
            let mut lin = Linear::new(w.clone(), false).unwrap();
            assert!(lin.fuse_bias(&b));
            assert!(lin.fuse_activation(Activation::Relu));
            let ctx = RunCtx { batch: rows };
            let host = lin.run(std::slice::from_ref(&x), &ctx).unwrap().remove(0);
            lin.weight_host = None;
            let candle = lin.run(std::slice::from_ref(&x), &ctx).unwrap().remove(0);
            let want = reference(&x, &w, &b);
            for got in [host, candle] {
                let d = (got - &want)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(d < 1e-3 * (k as f32).sqrt(), "{rows}x{k}x{m}: {d}");
            }
        }
    }

    #[test]
    fn bias_after_activation_is_not_absorbed() {
        let w = Tensor::ones((2, 3), DType::F32, &Device::Cpu).unwrap();
        let mut lin = Linear::new(w, false).unwrap();
        assert!(lin.fuse_activation(Activation::Relu));
        assert!(!lin.fuse_bias(&Tensor::ones(3, DType::F32, &Device::Cpu).unwrap()));
        // A bias that does not run along the output axis is refused.
        let mut lin = Linear::new(Tensor::ones((2, 3), DType::F32, &Device::Cpu).unwrap(), false).unwrap();
        assert!(!lin.fuse_bias(&Tensor::ones((4, 1), DType::F32, &Device::Cpu).unwrap()));
    }
}
