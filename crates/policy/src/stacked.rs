//! C same-architecture MLPs run as one pass. All C policies read the same
//! state, so the first layer is one wider layer `[K, C*M0]` (the C weight
//! matrices side by side); every later layer runs policy `c` on its block
//! of columns of one shared `[B, C*M]` buffer, with strided reads and
//! writes and no copies. The output `[B, C*A]` is the Q tensor `[B, C, A]`
//! as it lies in memory.
//!
//! On the host each layer is a `PackedDense` (weights packed at load time);
//! on another device, one matmul for the first layer and a batched matmul
//! `[C, B, M] x [C, M, M']` for each later one.

use std::cell::RefCell;

use candle_core::{DType, Device, Tensor};

use crate::error::{Error, Result};
use legible_core::engine::dense::{DenseLayer, Input, Output, PackedDense};
use legible_core::engine::{host, threads};
use legible_onnx::ops::activation::Activation;

thread_local! {
    /// [`StackedMlp::forward_host_into`]'s hidden layers, per thread: every
    /// set this thread runs shares them (they grow to the widest).
    static SCRATCH: RefCell<[Vec<f32>; 2]> = RefCell::default();
}

/// The MLPs of a [`SetForm::Stacked`](crate::SetForm::Stacked) set: `C`
/// chains of dense layers of one shape, run as one pass from shared states
/// `[B, K]` to Q-values `[B, C, A]`. The loader builds it when every
/// policy's network is such a chain.
#[derive(Debug)]
pub struct StackedMlp {
    policies: usize,
    input: usize,
    actions: usize,
    host: Option<HostLayers>,
    device: DeviceLayers,
}

#[derive(Debug)]
struct HostLayers {
    first: PackedDense,
    /// `rest[l][c]`: layer `l + 1` of policy `c`.
    rest: Vec<Vec<PackedDense>>,
}

#[derive(Debug)]
struct DeviceLayers {
    /// `[K, C*M0]`, `[C*M0]`.
    first: (Tensor, Tensor, Option<Activation>),
    /// `[C, M, M']`, `[C, 1, M']`.
    rest: Vec<(Tensor, Tensor, Option<Activation>)>,
}

impl StackedMlp {
    /// Stack `chains[c]` (policy `c`'s layers), or `Ok(None)` when they do
    /// not share one architecture (sizes and activations).
    pub(crate) fn new(chains: &[Vec<DenseLayer>], device: &Device) -> Result<Option<StackedMlp>> {
        let Some(first) = chains.first() else {
            return Ok(None);
        };
        let same = chains.iter().all(|c| {
            c.len() == first.len()
                && c.iter().zip(first).all(|(a, b)| {
                    a.weight.dims() == b.weight.dims()
                        && a.activation == b.activation
                        && a.weight.dtype() == DType::F32
                })
        });
        if !same || first.is_empty() {
            return Ok(None);
        }
        let ctx = |e| Error::tensor("stacking the policies' layers", e);
        let policies = chains.len();
        let layer = |l: usize| chains.iter().map(move |c| &c[l]);
        let bias_of = |d: &DenseLayer| -> candle_core::Result<Tensor> {
            match &d.bias {
                Some(b) => b.to_dtype(DType::F32)?.flatten_all()?.to_device(device),
                None => Tensor::zeros(d.out_features(), DType::F32, device),
            }
        };
        // Device form.
        let w0: Vec<Tensor> = layer(0)
            .map(|d| d.weight.to_device(device))
            .collect::<candle_core::Result<_>>()
            .map_err(ctx)?;
        let b0: Vec<Tensor> = layer(0)
            .map(bias_of)
            .collect::<candle_core::Result<_>>()
            .map_err(ctx)?;
        let first_dev = (
            Tensor::cat(&w0, 1).map_err(ctx)?,
            Tensor::cat(&b0, 0).map_err(ctx)?,
            first[0].activation,
        );
        let mut rest_dev = Vec::new();
        for (l, spec) in first.iter().enumerate().skip(1) {
            let w: Vec<Tensor> = layer(l)
                .map(|d| d.weight.to_device(device))
                .collect::<candle_core::Result<_>>()
                .map_err(ctx)?;
            let b: Vec<Tensor> = layer(l)
                .map(|d| bias_of(d).and_then(|b| b.unsqueeze(0)))
                .collect::<candle_core::Result<_>>()
                .map_err(ctx)?;
            rest_dev.push((
                Tensor::stack(&w, 0).map_err(ctx)?,
                Tensor::stack(&b, 0).map_err(ctx)?,
                spec.activation,
            ));
        }
        // Host form.
        let host = if host::is_host(device) {
            let pack = |w: &Tensor, b: &Tensor, act| -> candle_core::Result<PackedDense> {
                let (k, m) = w.dims2()?;
                let b = host::to_f32_vec(b)?;
                PackedDense::new(host::to_f32_vec(w)?, k, m, Some(&b), act).map_err(candle_core::Error::wrap)
            };
            let first = pack(&first_dev.0, &first_dev.1, first_dev.2).map_err(ctx)?;
            let mut rest = Vec::new();
            for l in 1..chains[0].len() {
                let per_policy = layer(l)
                    .map(|d| pack(&d.weight, &bias_of(d)?, d.activation))
                    .collect::<candle_core::Result<Vec<_>>>()
                    .map_err(ctx)?;
                rest.push(per_policy);
            }
            Some(HostLayers { first, rest })
        } else {
            None
        };
        Ok(Some(StackedMlp {
            policies,
            input: first[0].in_features(),
            actions: first.last().expect("non-empty chain").out_features(),
            host,
            device: DeviceLayers {
                first: first_dev,
                rest: rest_dev,
            },
        }))
    }

    /// `A`, the Q-values per policy.
    pub fn actions(&self) -> usize {
        self.actions
    }

    /// Q-values `[B, C, A]` for states `[B, K]` (f32, checked by the set).
    pub(crate) fn forward(&self, states: &Tensor) -> Result<Tensor> {
        let rows = states.dims()[0];
        let ctx = |e| Error::tensor("running the stacked policies", e);
        if let (Some(h), DType::F32) = (&self.host, states.dtype()) {
            let x = states.contiguous().map_err(ctx)?;
            if let Some(q) = host::with_f32(&x, |xs| self.run_host_split(h, xs, rows)) {
                return Tensor::from_vec(q, (rows, self.policies, self.actions), states.device())
                    .map_err(ctx);
            }
        }
        self.run_device(states).map_err(ctx)
    }

    /// Q-values `[B, C, A]` for host states `[B, K]` read in place, or
    /// `None` when the set has no host layers (another device).
    pub(crate) fn forward_host(
        &self,
        states: &[f32],
        rows: usize,
        device: &Device,
    ) -> Result<Option<Tensor>> {
        let Some(h) = &self.host else { return Ok(None) };
        if !host::is_host(device) {
            return Ok(None);
        }
        let q = self.run_host_split(h, states, rows);
        Tensor::from_vec(q, (rows, self.policies, self.actions), device)
            .map(Some)
            .map_err(|e| Error::tensor("running the stacked policies", e))
    }

    /// [`Self::run_host`] over row blocks on several threads when
    /// `engine::threads` allows and the batch carries enough work.
    fn run_host_split(&self, h: &HostLayers, x: &[f32], rows: usize) -> Vec<f32> {
        let per_row =
            h.first.k() * h.first.m() + h.rest.iter().flatten().map(|d| d.k() * d.m()).sum::<usize>();
        // Blocks of whole 6-row tiles, at least two tiles each.
        let blocks = threads::max_threads().min(rows / 12).max(1);
        if blocks == 1 {
            return self.run_host(h, x, rows);
        }
        let size = (rows.div_ceil(blocks)).div_ceil(6) * 6;
        let blocks = rows.div_ceil(size);
        let parts = threads::map_parts(blocks, rows * per_row, |i| {
            let lo = i * size;
            let n = size.min(rows - lo);
            self.run_host(h, &x[lo * self.input..(lo + n) * self.input], n)
        });
        parts.concat()
    }

    fn run_host(&self, h: &HostLayers, x: &[f32], rows: usize) -> Vec<f32> {
        let mut out = Vec::new();
        self.run_host_into(h, x, rows, &mut Default::default(), &mut out);
        out
    }

    /// Q-values `[rows, C, A]` of host states into `out` on this thread,
    /// the hidden layers in `scratch` (two buffers taking turns): with
    /// buffers that have grown to the batch, no allocation. Each layer
    /// writes straight into the buffer the next one reads, the last one
    /// into `out`.
    fn run_host_into(
        &self,
        h: &HostLayers,
        x: &[f32],
        rows: usize,
        scratch: &mut [Vec<f32>; 2],
        out: &mut Vec<f32>,
    ) {
        let c = self.policies;
        let [even, odd] = scratch;
        let last = h.rest.len();
        let first_out = if last == 0 { &mut *out } else { &mut *even };
        h.first
            .run(Input::strided(x, h.first.k(), rows), Output::vec(first_out));
        let mut width = h.first.m();
        let mut per_policy = width / c;
        for (l, layer) in h.rest.iter().enumerate() {
            let m = layer[0].m();
            assert!(
                layer.len() == c && layer.iter().all(|d| d.m() == m),
                "stacked policies' layers share one shape"
            );
            // Layer `l` of `rest` reads `even` for even `l`, `odd` for odd.
            let (cur, next): (&[f32], &mut Vec<f32>) = match (l + 1 == last, l % 2 == 0) {
                (true, true) => (&even[..], &mut *out),
                (true, false) => (&odd[..], &mut *out),
                (false, true) => (&even[..], &mut *odd),
                (false, false) => (&odd[..], &mut *even),
            };
            let n = rows * c * m;
            // Policy `p` writes columns `p * m..(p + 1) * m` of every row:
            // together the whole buffer, which is not zero-filled first.
            next.clear();
            next.reserve(n);
            let spare = &mut next.spare_capacity_mut()[..n];
            for (p, dense) in layer.iter().enumerate() {
                dense.run(
                    Input::strided(&cur[p * per_policy..], width, rows),
                    Output::uninit(&mut spare[p * m..], c * m),
                );
            }
            // SAFETY: `Output::uninit`'s call wrote columns `0..m` of each of the
            // `rows` rows at stride `c * m` from column `p * m`, for every
            // `p < c` (each policy's layer `m` wide, asserted above): all
            // `n` floats.
            unsafe { next.set_len(n) };
            width = c * m;
            per_policy = m;
        }
    }

    /// Q-values `[rows, C, A]` of host states `[rows, K]` (checked by the
    /// set) into `out`, on the calling thread with its own scratch (no
    /// allocation once warm, no lock: each thread has its buffers), or
    /// `false` when the set has no host layers (another device). For the
    /// few rows of a policy step; a batch large enough to split over
    /// threads takes the batched path.
    pub(crate) fn forward_host_into(
        &self,
        states: &[f32],
        rows: usize,
        device: &Device,
        out: &mut Vec<f32>,
    ) -> bool {
        let Some(h) = &self.host else { return false };
        if !host::is_host(device) {
            return false;
        }
        if rows >= 12 && threads::max_threads() > 1 {
            // Enough rows to split over threads: the batched path.
            *out = self.run_host_split(h, states, rows);
            return true;
        }
        SCRATCH.with(|cell| match cell.try_borrow_mut() {
            Ok(mut s) => self.run_host_into(h, states, rows, &mut s, out),
            Err(_) => self.run_host_into(h, states, rows, &mut Default::default(), out),
        });
        true
    }

    fn run_device(&self, states: &Tensor) -> candle_core::Result<Tensor> {
        let rows = states.dims()[0];
        let (w, b, act) = &self.device.first;
        let mut x = states.matmul(w)?.broadcast_add(b)?;
        if let Some(a) = act {
            x = a.apply(&x)?;
        }
        // [B, C*M] -> [C, B, M]
        let m = x.dims()[1] / self.policies;
        let mut x = x
            .reshape((rows, self.policies, m))?
            .transpose(0, 1)?
            .contiguous()?;
        for (w, b, act) in &self.device.rest {
            x = x.matmul(w)?.broadcast_add(b)?;
            if let Some(a) = act {
                x = a.apply(&x)?;
            }
        }
        x.transpose(0, 1)?.contiguous()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chain(sizes: &[usize]) -> Vec<DenseLayer> {
        let dev = Device::Cpu;
        let last = sizes.len() - 2;
        sizes
            .windows(2)
            .enumerate()
            .map(|(i, io)| DenseLayer {
                weight: Tensor::rand(-1f32, 1f32, (io[0], io[1]), &dev).unwrap(),
                bias: (i % 2 == 0).then(|| Tensor::rand(-1f32, 1f32, io[1], &dev).unwrap()),
                activation: (i < last).then_some(Activation::Relu),
            })
            .collect()
    }

    /// The host path, the candle-ops path other devices take, and each
    /// policy's layers run alone all agree.
    #[test]
    fn host_device_and_per_policy_paths_agree() {
        let sizes = [5usize, 17, 9, 3];
        let chains: Vec<_> = (0..5).map(|_| chain(&sizes)).collect();
        let set = StackedMlp::new(&chains, &Device::Cpu)
            .unwrap()
            .expect("same architecture");
        let h = set.host.as_ref().unwrap();
        for rows in [1usize, 6, 13] {
            let x = Tensor::rand(-1f32, 1f32, (rows, 5), &Device::Cpu).unwrap();
            let xs = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let host = set.run_host(h, &xs, rows);
            let dev = set
                .run_device(&x)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            for (a, b) in dev.iter().zip(&host) {
                assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
            }
            for (c, layers) in chains.iter().enumerate() {
                let mut y = x.clone();
                for d in layers {
                    y = y.matmul(&d.weight).unwrap();
                    if let Some(b) = &d.bias {
                        y = y.broadcast_add(b).unwrap();
                    }
                    if let Some(a) = d.activation {
                        y = a.apply(&y).unwrap();
                    }
                }
                let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                for r in 0..rows {
                    for j in 0..3 {
                        let (got, want) = (host[(r * 5 + c) * 3 + j], y[r * 3 + j]);
                        assert!((got - want).abs() <= 1e-5 * (1.0 + want.abs()));
                    }
                }
            }
        }
    }
}
