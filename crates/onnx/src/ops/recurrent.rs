//! GRU and LSTM (opsets 7 to 22): recurrent Q-networks (DRQN-style, a
//! window of observations in, Q-values out), as PyTorch's `nn.GRU` and
//! `nn.LSTM` export them.
//!
//! Per direction, the input projection of every time step is one matmul
//! (`X W^T + Wb` over `[T * B, I]`); the recurrence then runs step by step
//! (`H R^T + Rb`, the gates, the state update): in plain loops on the CPU,
//! in candle ops elsewhere (the reference the host path is tested against). Weights and
//! biases must be constants (initializers), as every exporter writes them;
//! the initial states may be computed at run time (PyTorch exports a
//! `ConstantOfShape` of the batch size). Supported: both layouts,
//! `direction` forward / reverse / bidirectional, `linear_before_reset`,
//! `clip`, LSTM `input_forget` and peepholes, the spec's activation
//! functions with their alpha/beta. `sequence_lens` is accepted only when it
//! is a constant equal to the sequence length everywhere (padded batches
//! are what `nn.utils.rnn.pack_padded_sequence` exports, and that is not
//! supported).
//!
//! Why one file of ~700 lines: GRU and LSTM share the attribute parsing,
//! the one-matmul input projection, the direction loop and the gate
//! activations; it splits by op when a third recurrent op arrives.

use candle_core::{DType, Tensor, D};

use crate::error::Result;
use crate::fact::{Dim, Fact};
use crate::ops::{BuildCtx, Built, Kernel, KernelInfo, Registry, RunCtx};
use legible_core::engine::dense::{Input, Output, PackedDense};
use legible_core::engine::vmath;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Cell {
    Gru { linear_before_reset: bool },
    Lstm { input_forget: bool },
}

impl Cell {
    fn gates(self) -> usize {
        match self {
            Cell::Gru { .. } => 3,
            Cell::Lstm { .. } => 4,
        }
    }

    fn activations(self) -> usize {
        match self {
            Cell::Gru { .. } => 2,
            Cell::Lstm { .. } => 3,
        }
    }

    /// Y and Y_h, and Y_c for an LSTM.
    fn outputs(self) -> usize {
        match self {
            Cell::Gru { .. } => 2,
            Cell::Lstm { .. } => 3,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Cell::Gru { .. } => "GRU",
            Cell::Lstm { .. } => "LSTM",
        }
    }
}

/// The spec's activation functions (`activations`, with `activation_alpha`
/// and `activation_beta` consumed in order by those that take them).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Act {
    Sigmoid,
    Tanh,
    Relu,
    LeakyRelu(f64),
    ThresholdedRelu(f64),
    HardSigmoid(f64, f64),
    Affine(f64, f64),
    ScaledTanh(f64, f64),
    Elu(f64),
    Softsign,
    Softplus,
}

impl Act {
    fn apply(self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Act::Sigmoid => candle_nn::ops::sigmoid(x),
            Act::Tanh => x.tanh(),
            Act::Relu => x.relu(),
            Act::LeakyRelu(a) => x.ge(0.0)?.where_cond(x, &x.affine(a, 0.0)?),
            Act::ThresholdedRelu(a) => x.gt(a)?.to_dtype(x.dtype())?.mul(x),
            Act::HardSigmoid(a, b) => x.affine(a, b)?.clamp(0.0, 1.0),
            Act::Affine(a, b) => x.affine(a, b),
            Act::ScaledTanh(a, b) => x.affine(b, 0.0)?.tanh()?.affine(a, 0.0),
            Act::Elu(a) => x.elu(a),
            Act::Softsign => x.div(&(x.abs()? + 1.0)?),
            // log(1 + e^x), stable for large x.
            Act::Softplus => x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?,
        }
    }

    /// The same function over a slice, in place (the host path).
    fn apply_slice(self, v: &mut [f32]) {
        match self {
            Act::Sigmoid => vmath::sigmoid_slice(v),
            Act::Tanh => vmath::tanh_slice(v),
            other => v.iter_mut().for_each(|x| *x = other.scalar(*x)),
        }
    }

    /// The same function on one value.
    fn scalar(self, x: f32) -> f32 {
        match self {
            Act::Sigmoid => vmath::sigmoid(x),
            Act::Tanh => vmath::tanh(x),
            // NaN kept (`f32::max` would make it 0).
            Act::Relu => {
                if x < 0.0 {
                    0.0
                } else {
                    x
                }
            }
            Act::LeakyRelu(a) => {
                if x >= 0.0 {
                    x
                } else {
                    a as f32 * x
                }
            }
            Act::ThresholdedRelu(a) => {
                if x > a as f32 {
                    x
                } else {
                    0.0
                }
            }
            Act::HardSigmoid(a, b) => (a as f32 * x + b as f32).clamp(0.0, 1.0),
            Act::Affine(a, b) => a as f32 * x + b as f32,
            Act::ScaledTanh(a, b) => a as f32 * (b as f32 * x).tanh(),
            Act::Elu(a) => {
                if x >= 0.0 {
                    x
                } else {
                    a as f32 * (x.exp() - 1.0)
                }
            }
            Act::Softsign => x / (1.0 + x.abs()),
            Act::Softplus => x.max(0.0) + (-x.abs()).exp().ln_1p(),
        }
    }
}

/// One direction's constants: `W^T` `[I, G*H]`, `R^T` `[H, G*H]`, the input
/// bias `Wb` and recurrence bias `Rb` `[G*H]`, LSTM peepholes `[3, H]`.
#[derive(Debug)]
struct Direction {
    w_t: Tensor,
    r_t: Tensor,
    wb: Tensor,
    rb: Tensor,
    peepholes: Option<[Tensor; 3]>,
    reverse: bool,
    acts: Vec<Act>,
    /// Host copies for the CPU path: `R^T` row-major `[H, G*H]`, `Rb`,
    /// peepholes `[3 * H]` (i, o, f).
    host: HostWeights,
}

#[derive(Debug)]
struct HostWeights {
    r_t: Vec<f32>,
    rb: Vec<f32>,
    peepholes: Option<Vec<f32>>,
    /// `H R^T + Rb` for a batch of rows (every SIMD level has the packed
    /// kernel).
    dense: PackedDense,
}

impl HostWeights {
    fn new(
        r_t: Vec<f32>,
        rb: Vec<f32>,
        peepholes: Option<Vec<f32>>,
        hidden: usize,
    ) -> legible_core::Result<HostWeights> {
        let g = rb.len();
        let dense = PackedDense::new(r_t.clone(), hidden, g, Some(&rb), None)?;
        Ok(HostWeights {
            r_t,
            rb,
            peepholes,
            dense,
        })
    }
}

#[derive(Debug)]
struct Recurrent {
    cell: Cell,
    hidden: usize,
    batch_first: bool,
    clip: Option<f64>,
    dirs: Vec<Direction>,
    /// Which run-time inputs follow X: initial_h, initial_c.
    has_h0: bool,
    has_c0: bool,
}

impl Recurrent {
    fn clip(&self, x: Tensor) -> candle_core::Result<Tensor> {
        match self.clip {
            Some(c) => x.clamp(-c, c),
            None => Ok(x),
        }
    }

    /// [`Recurrent::run_direction`] on the CPU: the recurrence in plain
    /// loops over the host copies (a few hundred multiply-adds per step
    /// cost less than one candle op's dispatch). `xw` is `[T, B, G*H]`,
    /// `h` and `c` `[B, H]`, updated in place; returns `Y` `[T, B, H]`.
    fn run_direction_host(
        &self,
        d: &Direction,
        xw: &[f32],
        b: usize,
        h: &mut [f32],
        c: &mut [f32],
    ) -> Vec<f32> {
        let hs = self.hidden;
        let g = self.cell.gates() * hs;
        let t_len = xw.len() / (b * g);
        let w = &d.host;
        let clip = |v: f32| match self.clip {
            Some(c) => v.clamp(-c as f32, c as f32),
            None => v,
        };
        let mut ys = vec![0f32; t_len * b * hs];
        let mut hr = vec![0f32; b * g];
        let mut rh = vec![0f32; hs];
        let mut hrh = vec![0f32; hs];
        // out = bias + v · M[:, col0..col0 + out.len()], M row-major [H, G*H].
        let matvec = |v: &[f32], col0: usize, bias: &[f32], out: &mut [f32]| {
            out.copy_from_slice(bias);
            for (k, &vk) in v.iter().enumerate() {
                if vk != 0.0 {
                    let row = &w.r_t[k * g + col0..k * g + col0 + out.len()];
                    for (o, &m) in out.iter_mut().zip(row) {
                        *o += vk * m;
                    }
                }
            }
        };
        // Gate buffers `[B * H]`: each activation runs over one whole slice
        // per step (vectorised, `engine::vmath`).
        let n = b * hs;
        let [mut g0, mut g1, mut g2, mut g3] = [0, 1, 2, 3].map(|_| vec![0f32; n]);
        // Pre-activation `k` of output `(bi, j)`: input projection + recurrence.
        let at = |bi: usize, k: usize, j: usize| bi * g + k * hs + j;
        for t in time_steps(t_len, d.reverse) {
            match b {
                // Batches through the packed kernel; one row is a GEMV.
                2.. => w.dense.run(Input::strided(h, hs, b), Output::to(&mut hr, g)),
                _ => {
                    for bi in 0..b {
                        let hrow = &h[bi * hs..(bi + 1) * hs];
                        matvec(hrow, 0, &w.rb, &mut hr[bi * g..(bi + 1) * g]);
                    }
                }
            }
            let x = &xw[t * b * g..(t + 1) * b * g];
            let pre = |bi: usize, k: usize, j: usize| x[at(bi, k, j)] + hr[at(bi, k, j)];
            match self.cell {
                Cell::Gru { linear_before_reset } => {
                    // Gate order z, r, h.
                    let (f, gf) = (d.acts[0], d.acts[1]);
                    let (z, r, nn) = (&mut g0, &mut g1, &mut g2);
                    for bi in 0..b {
                        for j in 0..hs {
                            z[bi * hs + j] = clip(pre(bi, 0, j));
                            r[bi * hs + j] = clip(pre(bi, 1, j));
                        }
                    }
                    f.apply_slice(z);
                    f.apply_slice(r);
                    for bi in 0..b {
                        if linear_before_reset {
                            for j in 0..hs {
                                let q = bi * hs + j;
                                nn[q] = clip(x[at(bi, 2, j)] + r[q] * hr[at(bi, 2, j)]);
                            }
                        } else {
                            for j in 0..hs {
                                rh[j] = r[bi * hs + j] * h[bi * hs + j];
                            }
                            matvec(&rh, 2 * hs, &w.rb[2 * hs..], &mut hrh);
                            for j in 0..hs {
                                nn[bi * hs + j] = clip(x[at(bi, 2, j)] + hrh[j]);
                            }
                        }
                    }
                    gf.apply_slice(nn);
                    for q in 0..n {
                        h[q] = (1.0 - z[q]) * nn[q] + z[q] * h[q];
                    }
                }
                Cell::Lstm { input_forget } => {
                    // Gate order i, o, f, c; peepholes i, o, f.
                    let (f, gc, hc) = (d.acts[0], d.acts[1], d.acts[2]);
                    let p = |k: usize, j: usize| w.peepholes.as_ref().map_or(0.0, |p| p[k * hs + j]);
                    let (ig, fg, cg, og) = (&mut g0, &mut g1, &mut g2, &mut g3);
                    for bi in 0..b {
                        for j in 0..hs {
                            let q = bi * hs + j;
                            ig[q] = clip(pre(bi, 0, j) + p(0, j) * c[q]);
                            fg[q] = clip(pre(bi, 2, j) + p(2, j) * c[q]);
                            cg[q] = clip(pre(bi, 3, j));
                        }
                    }
                    f.apply_slice(ig);
                    if input_forget {
                        for q in 0..n {
                            fg[q] = 1.0 - ig[q];
                        }
                    } else {
                        f.apply_slice(fg);
                    }
                    gc.apply_slice(cg);
                    for bi in 0..b {
                        for j in 0..hs {
                            let q = bi * hs + j;
                            c[q] = fg[q] * c[q] + ig[q] * cg[q];
                            og[q] = clip(pre(bi, 1, j) + p(1, j) * c[q]);
                        }
                    }
                    f.apply_slice(og);
                    h.copy_from_slice(c);
                    hc.apply_slice(h);
                    for q in 0..n {
                        h[q] *= og[q];
                    }
                }
            }
            ys[t * b * hs..(t + 1) * b * hs].copy_from_slice(h);
        }
        ys
    }

    /// One direction over `x` `[T, B, I]` from `(h, c)` `[B, H]`: the
    /// outputs `[T, B, H]` in time order and the final states.
    fn run_direction(
        &self,
        d: &Direction,
        x: &Tensor,
        mut h: Tensor,
        mut c: Tensor,
        allow_host: bool,
    ) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
        let (t_len, b, i) = x.dims3()?;
        let (hs, g) = (self.hidden, self.cell.gates() * self.hidden);
        let xw = x
            .reshape((t_len * b, i))?
            .matmul(&d.w_t)?
            .broadcast_add(&d.wb)?
            .reshape((t_len, b, g))?;
        if allow_host && legible_core::engine::host::is_host(x.device()) && x.dtype() == DType::F32 {
            let host = |t: &Tensor| legible_core::engine::host::to_f32_vec(t);
            let (xw_host, mut hv, mut cv) = (host(&xw)?, host(&h)?, host(&c)?);
            let ys = self.run_direction_host(d, &xw_host, b, &mut hv, &mut cv);
            let dev = x.device();
            return Ok((
                Tensor::from_vec(ys, (t_len, b, hs), dev)?,
                Tensor::from_vec(hv, (b, hs), dev)?,
                Tensor::from_vec(cv, (b, hs), dev)?,
            ));
        }
        let gate = |all: &Tensor, k: usize| all.narrow(D::Minus1, k * hs, hs);
        let mut ys = Vec::with_capacity(t_len);
        for t in time_steps(t_len, d.reverse) {
            let xt = xw.get(t)?;
            match self.cell {
                Cell::Gru { linear_before_reset } => {
                    // Gate order z, r, h.
                    let (f, gf) = (d.acts[0], d.acts[1]);
                    let hr = h.matmul(&d.r_t)?.broadcast_add(&d.rb)?;
                    let z = f.apply(&self.clip((gate(&xt, 0)? + gate(&hr, 0)?)?)?)?;
                    let r = f.apply(&self.clip((gate(&xt, 1)? + gate(&hr, 1)?)?)?)?;
                    let pre = if linear_before_reset {
                        (gate(&xt, 2)? + (&r * gate(&hr, 2)?)?)?
                    } else {
                        let rh_t = d.r_t.narrow(1, 2 * hs, hs)?;
                        let rbh = d.rb.narrow(0, 2 * hs, hs)?;
                        (gate(&xt, 2)? + (&r * &h)?.matmul(&rh_t)?.broadcast_add(&rbh)?)?
                    };
                    let n = gf.apply(&self.clip(pre)?)?;
                    // H = (1 - z) n + z H
                    h = ((&n - (&z * &n)?)? + (&z * &h)?)?;
                }
                Cell::Lstm { input_forget } => {
                    // Gate order i, o, f, c.
                    let (f, gc, hc) = (d.acts[0], d.acts[1], d.acts[2]);
                    let all = (xt + h.matmul(&d.r_t)?.broadcast_add(&d.rb)?)?;
                    let peep = |k: usize, state: &Tensor| -> candle_core::Result<Tensor> {
                        let pre = gate(&all, k)?;
                        match &d.peepholes {
                            Some(p) => pre + state.broadcast_mul(&p[k])?,
                            None => Ok(pre),
                        }
                    };
                    let i_gate = f.apply(&self.clip(peep(0, &c)?)?)?;
                    let f_gate = if input_forget {
                        (1.0 - &i_gate)?
                    } else {
                        f.apply(&self.clip(peep(2, &c)?)?)?
                    };
                    let cand = gc.apply(&self.clip(gate(&all, 3)?)?)?;
                    c = ((&f_gate * &c)? + (&i_gate * &cand)?)?;
                    let o_gate = f.apply(&self.clip(peep(1, &c)?)?)?;
                    h = (o_gate * hc.apply(&c)?)?;
                }
            }
            ys.push(h.clone());
        }
        // In time order, whichever way the direction ran.
        if d.reverse {
            ys.reverse();
        }
        Ok((Tensor::stack(&ys, 0)?, h, c))
    }
}

impl Kernel for Recurrent {
    fn info(&self) -> KernelInfo {
        // a recurrence over the sequence: counted as unknown.
        KernelInfo {
            macs_per_output: None,
            ..KernelInfo::default()
        }
    }

    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = if self.batch_first {
            inputs[0].transpose(0, 1)?.contiguous()?
        } else {
            inputs[0].contiguous()?
        };
        let (_, b, _) = x.dims3()?;
        let nd = self.dirs.len();
        let mut next = 1;
        let mut state = |present: bool| -> candle_core::Result<Tensor> {
            if !present {
                return Tensor::zeros((nd, b, self.hidden), x.dtype(), x.device());
            }
            let s = inputs[next].clone();
            next += 1;
            let s = if self.batch_first { s.transpose(0, 1)? } else { s };
            if s.dims() != [nd, b, self.hidden] {
                candle_core::bail!(
                    "{}: initial state {:?}, expected [{nd}, {b}, {}] (directions, batch, hidden)",
                    self.cell.name(),
                    s.dims(),
                    self.hidden
                );
            }
            s.to_dtype(x.dtype())?.contiguous()
        };
        let h0 = state(self.has_h0)?;
        let c0 = state(self.has_c0)?;
        let (mut ys, mut hs, mut cs) = (Vec::new(), Vec::new(), Vec::new());
        for (k, d) in self.dirs.iter().enumerate() {
            let (y, h, c) = self.run_direction(d, &x, h0.get(k)?, c0.get(k)?, true)?;
            ys.push(y);
            hs.push(h);
            cs.push(c);
        }
        // Y [T, D, B, H], Y_h / Y_c [D, B, H] (layout 0).
        let y = Tensor::stack(&ys, 1)?;
        let (yh, yc) = (Tensor::stack(&hs, 0)?, Tensor::stack(&cs, 0)?);
        let mut outs = if self.batch_first {
            // Y [B, T, D, H], Y_h / Y_c [B, D, H].
            vec![
                y.permute((2, 0, 1, 3))?.contiguous()?,
                yh.transpose(0, 1)?.contiguous()?,
                yc.transpose(0, 1)?.contiguous()?,
            ]
        } else {
            vec![y, yh, yc]
        };
        outs.truncate(self.cell.outputs());
        Ok(outs)
    }

    fn label(&self) -> String {
        format!("{}({}x{})", self.cell.name(), self.dirs.len(), self.hidden)
    }
}

/// The order a direction visits the time steps in.
fn time_steps(t_len: usize, reverse: bool) -> Box<dyn Iterator<Item = usize>> {
    if reverse {
        Box::new((0..t_len).rev())
    } else {
        Box::new(0..t_len)
    }
}

fn parse_acts(ctx: &BuildCtx, cell: Cell, dirs: usize) -> Result<Vec<Vec<Act>>> {
    let per = cell.activations();
    let defaults = ["sigmoid", "tanh", "tanh"];
    let names: Vec<String> = match ctx.attrs.strings("activations")? {
        Some(v) => v,
        None => (0..dirs)
            .flat_map(|_| defaults[..per].iter().map(|s| s.to_string()))
            .collect(),
    };
    if names.len() != per * dirs {
        return Err(ctx.err(format!(
            "{} activations for {dirs} direction(s); {} takes {per} per direction",
            names.len(),
            cell.name()
        )));
    }
    let alphas = ctx.attrs.floats("activation_alpha")?.unwrap_or_default();
    let betas = ctx.attrs.floats("activation_beta")?.unwrap_or_default();
    let (mut ai, mut bi) = (0, 0);
    let take = |list: &[f32], i: &mut usize, default: f64| {
        let v = list.get(*i).map_or(default, |&v| v as f64);
        *i += 1;
        v
    };
    let mut acts = Vec::with_capacity(names.len());
    for name in &names {
        let act = match name.to_ascii_lowercase().as_str() {
            "sigmoid" => Act::Sigmoid,
            "tanh" => Act::Tanh,
            "relu" => Act::Relu,
            "leakyrelu" => Act::LeakyRelu(take(&alphas, &mut ai, 0.01)),
            "thresholdedrelu" => Act::ThresholdedRelu(take(&alphas, &mut ai, 1.0)),
            "hardsigmoid" => Act::HardSigmoid(take(&alphas, &mut ai, 0.2), take(&betas, &mut bi, 0.5)),
            "affine" => Act::Affine(take(&alphas, &mut ai, 1.0), take(&betas, &mut bi, 0.0)),
            "scaledtanh" => Act::ScaledTanh(take(&alphas, &mut ai, 1.0), take(&betas, &mut bi, 1.0)),
            "elu" => Act::Elu(take(&alphas, &mut ai, 1.0)),
            "softsign" => Act::Softsign,
            "softplus" => Act::Softplus,
            other => return Err(ctx.err(format!("activation '{other}' is not one of the spec's"))),
        };
        acts.push(act);
    }
    Ok(acts.chunks(per).map(<[Act]>::to_vec).collect())
}

/// A constant input as f32 with the expected shape.
fn weight(ctx: &BuildCtx, i: usize, what: &str, dims: &[usize]) -> Result<Tensor> {
    let f = ctx.input(i)?;
    let t = f
        .as_const()
        .ok_or_else(|| ctx.err(format!("{what} (input {i}) must be a constant initializer")))?;
    if t.dims() != dims {
        return Err(ctx.err(format!("{what} is {:?}, expected {dims:?}", t.dims())));
    }
    t.to_dtype(DType::F32)
        .map_err(|e| ctx.err(format!("{what}: {e}")))
}

fn build(ctx: &BuildCtx, cell: Cell) -> Result<Built> {
    let name = cell.name();
    let x = ctx.input(0)?;
    if x.dtype != DType::F32 {
        return Err(ctx.err(format!("{name} takes float32 input, got {:?}", x.dtype)));
    }
    let xs = ctx.shape(0)?;
    if xs.len() != 3 {
        return Err(ctx.err(format!("X must be rank 3, got {}", x.shape_string())));
    }
    let batch_first = ctx.attrs.int_or("layout", 0)? == 1;
    let (t_dim, b_dim, i_dim) = if batch_first {
        (xs[1], xs[0], xs[2])
    } else {
        (xs[0], xs[1], xs[2])
    };
    let input_size = i_dim
        .as_known()
        .ok_or_else(|| ctx.err("the input size (X's last axis) must be known".to_string()))?
        as usize;
    let hidden =
        ctx.attrs
            .int("hidden_size")?
            .filter(|&h| h > 0)
            .ok_or_else(|| ctx.err("hidden_size must be given and positive".to_string()))? as usize;
    let direction = ctx.attrs.string_or("direction", "forward")?;
    let reverse: Vec<bool> = match direction.as_str() {
        "forward" => vec![false],
        "reverse" => vec![true],
        "bidirectional" => vec![false, true],
        other => {
            return Err(ctx.err(format!(
                "direction '{other}' is not forward, reverse or bidirectional"
            )))
        }
    };
    let nd = reverse.len();
    let g = cell.gates() * hidden;
    let w = weight(ctx, 1, "W", &[nd, g, input_size])?;
    let r = weight(ctx, 2, "R", &[nd, g, hidden])?;
    let bias = match ctx.opt_input(3) {
        Some(_) => Some(weight(ctx, 3, "B", &[nd, 2 * g])?),
        None => None,
    };
    if let Some(f) = ctx.opt_input(4) {
        let lens = f
            .as_const()
            .ok_or_else(|| ctx.err("sequence_lens computed at run time is not supported".to_string()))?;
        let lens: Vec<i64> = crate::ops::const_to_i64(lens).map_err(|e| ctx.err(e.to_string()))?;
        if t_dim.as_known().is_none() || lens.iter().any(|&l| Some(l) != t_dim.as_known()) {
            return Err(ctx.err(
                "sequence_lens shorter than the sequence (a padded batch) is not supported".to_string(),
            ));
        }
    }
    let has_h0 = ctx.opt_input(5).is_some();
    let peephole_input = matches!(cell, Cell::Lstm { .. }).then_some(7);
    let has_c0 = matches!(cell, Cell::Lstm { .. }) && ctx.opt_input(6).is_some();
    let peepholes = match peephole_input.and_then(|i| ctx.opt_input(i).map(|_| i)) {
        Some(i) => Some(weight(ctx, i, "P", &[nd, 3 * hidden])?),
        None => None,
    };
    let acts = parse_acts(ctx, cell, nd)?;
    let clip = ctx.attrs.float("clip")?.map(|c| c as f64);
    let mut dirs = Vec::with_capacity(nd);
    let e = |err: candle_core::Error| ctx.err(err.to_string());
    for (k, (&rev, acts)) in reverse.iter().zip(acts).enumerate() {
        let (wb, rb) = match &bias {
            Some(b) => {
                let b = b.get(k).map_err(e)?;
                (b.narrow(0, 0, g).map_err(e)?, b.narrow(0, g, g).map_err(e)?)
            }
            None => {
                let z = Tensor::zeros(g, DType::F32, ctx.device).map_err(e)?;
                (z.clone(), z)
            }
        };
        let peepholes = match &peepholes {
            Some(p) => {
                let p = p.get(k).map_err(e)?;
                let part = |j: usize| p.narrow(0, j * hidden, hidden).map_err(e);
                Some([part(0)?, part(1)?, part(2)?])
            }
            None => None,
        };
        let r_t = r.get(k).and_then(|t| t.t()?.contiguous()).map_err(e)?;
        let host = HostWeights::new(
            legible_core::engine::host::to_f32_vec(&r_t).map_err(e)?,
            legible_core::engine::host::to_f32_vec(&rb).map_err(e)?,
            match &peepholes {
                Some(p) => {
                    Some(legible_core::engine::host::to_f32_vec(&Tensor::cat(p, 0).map_err(e)?).map_err(e)?)
                }
                None => None,
            },
            hidden,
        )
        .map_err(|err| ctx.err(err.to_string()))?;
        dirs.push(Direction {
            w_t: w.get(k).and_then(|t| t.t()?.contiguous()).map_err(e)?,
            r_t,
            wb,
            rb,
            peepholes,
            reverse: rev,
            acts,
            host,
        });
    }
    let mut inputs = vec![0];
    if has_h0 {
        inputs.push(5);
    }
    if has_c0 {
        inputs.push(6);
    }
    let h = Dim::known(hidden as i64);
    let d = Dim::known(nd as i64);
    let (y, state) = if batch_first {
        (vec![b_dim, t_dim, d, h], vec![b_dim, d, h])
    } else {
        (vec![t_dim, d, b_dim, h], vec![d, b_dim, h])
    };
    let n_out = cell.outputs();
    let mut outs = vec![Fact::new(DType::F32, y), Fact::new(DType::F32, state.clone())];
    if n_out == 3 {
        outs.push(Fact::new(DType::F32, state));
    }
    outs.truncate(ctx.n_outputs.clamp(1, n_out));
    let kernel = Recurrent {
        cell,
        hidden,
        batch_first,
        clip,
        dirs,
        has_h0,
        has_c0,
    };
    Ok(Built::kernel(kernel, inputs, outs))
}

fn build_gru(ctx: &BuildCtx) -> Result<Built> {
    let linear_before_reset = ctx.attrs.int_or("linear_before_reset", 0)? != 0;
    build(ctx, Cell::Gru { linear_before_reset })
}

fn build_lstm(ctx: &BuildCtx) -> Result<Built> {
    let input_forget = ctx.attrs.int_or("input_forget", 0)? != 0;
    build(ctx, Cell::Lstm { input_forget })
}

/// Register `GRU` and `LSTM`.
pub(crate) fn register(r: &mut Registry) {
    r.add("GRU", build_gru);
    r.add("LSTM", build_lstm);
}

#[cfg(test)]
mod tests;
