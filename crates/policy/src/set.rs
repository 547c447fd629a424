//! [`PolicySet`]: C policies loaded from a policy set file, answering
//! "Q-values of every policy for these B states" as one `[B, C, A]` tensor.
//! This file runs a set; `load.rs` builds one from its file.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::checks::StateCheck;
use super::network::{QNetwork, StateSpec};
use super::stacked::StackedMlp;
use super::tabular::Tables;
use super::view::View;
use legible_core::engine::chunks::forward_in_chunks;
use legible_core::error::{Error, Result};
use legible_head::{LegibilityHead, LegibilityInputs, LegibilityOutput, Prior};

/// How the set computes its Q-values (the four forms of the set file).
/// Every `Vec` with one entry per policy is in policy order.
#[derive(Debug)]
pub enum SetForm {
    /// One network per policy, same architecture: stacked into one pass.
    /// The networks stay for [`PolicySet::q_values_sequential`].
    Stacked {
        /// The policies' dense layers side by side, run as one pass.
        stacked: Box<StackedMlp>,
        /// Each policy's own network.
        networks: Vec<Box<dyn QNetwork>>,
    },
    /// One network per policy, run one after another.
    Separate(Vec<Box<dyn QNetwork>>),
    /// One network over C views of the state, as one pass of B*C rows.
    Shared {
        /// The network every policy shares; it reads the views' output.
        network: Box<dyn QNetwork>,
        /// Each policy's view of the set's state.
        views: Vec<View>,
    },
    /// One network with H heads; `heads[c]` is policy c's.
    MultiHead {
        /// The network, with output `[B, H, A]` or `[B, H*A]`.
        network: Box<dyn QNetwork>,
        /// Each policy's head index, `< n_heads`.
        heads: Vec<usize>,
        /// `H`, the network's number of heads.
        n_heads: usize,
    },
    /// One Q-table per policy.
    Tabular(Tables),
}

impl SetForm {
    /// A short phrase for logs, `legible bench` and the server's model
    /// metadata, e.g. `"one multi-head network"`.
    pub fn describe(&self) -> &'static str {
        match self {
            SetForm::Stacked { .. } => "separate networks, stacked into one pass",
            SetForm::Separate(_) => "separate networks, run one after another",
            SetForm::Shared { .. } => "one shared network over per-policy views",
            SetForm::MultiHead { .. } => "one multi-head network",
            SetForm::Tabular(_) => "Q-tables",
        }
    }
}

/// The observer and legibility settings from the set file.
#[derive(Debug, Clone)]
pub struct SetSettings {
    /// The head from `[observer]` and `[legibility] alpha`, validated.
    pub head: LegibilityHead,
    /// The observer's prior over the policies; `None` is uniform.
    pub prior: Option<Vec<f64>>,
    /// The sequential observer's forgetting factor `lambda`, in `(0, 1]`.
    pub forgetting: f64,
    /// What states [`PolicySet::q_values`] lets through (`[checks]`).
    pub checks: StateCheck,
}

/// `C` policies loaded from a set file ([`Self::load`]), answering "the
/// Q-values of every policy for these `B` states" with one `[B, C, A]`
/// tensor ([`Self::q_values`]), the input of the legibility head
/// ([`Self::legibility`]).
#[derive(Debug)]
pub struct PolicySet {
    pub(crate) name: String,
    pub(crate) path: PathBuf,
    pub(crate) policies: Vec<String>,
    pub(crate) actions: usize,
    pub(crate) state: StateSpec,
    pub(crate) form: SetForm,
    pub(crate) device: Device,
    pub(crate) settings: SetSettings,
}

impl PolicySet {
    /// The file's `name`, else the file's stem.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The set file it was loaded from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The policies' names in file order: `policies()[c]` is index `c` of
    /// the Q tensor's `C` axis.
    pub fn policies(&self) -> &[String] {
        &self.policies
    }

    /// `C`, at least 1.
    pub fn n_policies(&self) -> usize {
        self.policies.len()
    }

    /// `A`, the same for every policy.
    pub fn n_actions(&self) -> usize {
        self.actions
    }

    /// The state one row of input holds.
    pub fn state(&self) -> &StateSpec {
        &self.state
    }

    /// Which of the four forms the file loaded into.
    pub fn form(&self) -> &SetForm {
        &self.form
    }

    /// Where the networks run and the Q-values land; states are moved
    /// here first.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The `[observer]` and `[legibility]` settings, validated at load.
    pub fn settings(&self) -> &SetSettings {
        &self.settings
    }

    /// The index of the policy called `name`.
    pub fn policy_index(&self, name: &str) -> Result<usize> {
        self.policies.iter().position(|p| p == name).ok_or_else(|| {
            Error::argument(
                "policy",
                format!(
                    "no policy '{name}' in set '{}' (policies: {})",
                    self.name,
                    self.policies.join(", ")
                ),
            )
        })
    }

    /// Q-values of every policy, `[B, C, A]` f32, on the set's device, for
    /// states `[B, ..state().dims]` of `state().dtype` (a tabular set takes
    /// integer states `[B]` or `[B, 1]`). Errors on another shape or dtype,
    /// an empty batch, or a non-finite state the set's [`StateCheck`] does
    /// not allow.
    pub fn q_values(&self, states: &Tensor) -> Result<Tensor> {
        self.q_values_with(states, self.settings.checks)
    }

    /// [`Self::q_values`] under `check` instead of the set's own (a
    /// caller's per-call opt-in).
    pub fn q_values_with(&self, states: &Tensor, check: StateCheck) -> Result<Tensor> {
        let states = self.check(states, check)?;
        let b = states.dims()[0];
        let q = match &self.form {
            SetForm::Stacked { stacked, .. } => stacked.forward(&states)?,
            SetForm::Separate(nets) => run_each(nets, &states)?,
            SetForm::Shared { network, views } => {
                // The B*C view rows are built a few network chunks at a
                // time: still in cache when the network reads them (all at
                // once, the ONNX tunnel set was 0.92x of one view at a time
                // at B=64), yet with few enough small view ops per batch
                // (one network chunk at a time made it 0.96x).
                let c = views.len();
                let per_chunk = (network.chunk_rows() / c).max(VIEW_CHUNK_STATES);
                // Views that each select along axis 1 (the tunnel's channel
                // picks) are one index_select of all their indices, whose
                // [n, c*k, ...] output already is the [n*c, k, ...] rows.
                let selects: Option<Vec<&Tensor>> = views.iter().map(|v| v.first_axis_select()).collect();
                let all_idx = selects
                    .map(|idx| Tensor::cat(&idx, 0))
                    .transpose()
                    .map_err(|e| Error::tensor("joining the policies' views", e))?;
                // The views' shared network: its work is not counted here (the row rule).
                forward_in_chunks(&states, per_chunk, None, |part| {
                    let n = part.dims()[0];
                    let rows = match &all_idx {
                        Some(idx) => part.index_select(idx, 1).and_then(|t| {
                            let mut dims = t.dims().to_vec();
                            dims[0] = n * c;
                            dims[1] /= c;
                            t.reshape(dims)
                        }),
                        None => {
                            let viewed = views.iter().map(|v| v.apply(&part)).collect::<Result<Vec<_>>>()?;
                            Tensor::stack(&viewed, 1).and_then(|t| t.flatten_to(1))
                        }
                    }
                    .map_err(|e| Error::tensor("stacking the policies' views", e))?;
                    network
                        .forward(&rows)?
                        .reshape((n, c, self.actions))
                        .map_err(|e| Error::tensor(format!("Q-values of {}", network.source().display()), e))
                })?
            }
            SetForm::MultiHead {
                network,
                heads,
                n_heads,
            } => {
                let q = network.forward(&states)?;
                let q = q
                    .reshape((b, *n_heads, self.actions))
                    .map_err(|e| Error::tensor(format!("heads of {}", network.source().display()), e))?;
                if heads.iter().copied().eq(0..*n_heads) {
                    q
                } else {
                    let idx: Vec<u32> = heads.iter().map(|&h| h as u32).collect();
                    Tensor::new(idx.as_slice(), q.device())
                        .and_then(|i| q.index_select(&i, 1))
                        .map_err(|e| Error::tensor("selecting the policies' heads", e))?
                }
            }
            SetForm::Tabular(t) => t.lookup(&states)?,
        };
        q.to_dtype(DType::F32)
            .map_err(|e| Error::tensor("Q-values to f32", e))
    }

    /// [`Self::q_values`] for f32 states held by the caller, `[B, ..state]`
    /// row-major in `states` with `dims` their shape. A stacked set on the
    /// CPU reads them in place (no copy into a tensor: what the Python
    /// package's zero-copy promise rests on); every other form copies them
    /// into a tensor first.
    pub fn q_values_f32(&self, states: &[f32], dims: &[usize]) -> Result<Tensor> {
        self.q_values_f32_with(states, dims, self.settings.checks)
    }

    /// [`Self::q_values_f32`] under `check` instead of the set's own.
    pub fn q_values_f32_with(&self, states: &[f32], dims: &[usize], check: StateCheck) -> Result<Tensor> {
        self.check_host(DType::F32, states.len(), dims)?;
        check.check_f32(states)?;
        if let SetForm::Stacked { stacked, .. } = &self.form {
            if let Some(q) = stacked.forward_host(states, dims[0], &self.device)? {
                return Ok(q);
            }
        }
        let t = Tensor::from_slice(states, dims, &Device::Cpu).map_err(|e| Error::tensor("states", e))?;
        // Checked above.
        self.q_values_with(
            &t,
            StateCheck {
                allow_non_finite: true,
                ..check
            },
        )
    }

    /// [`Self::q_values`] for i64 states held by the caller (copied into a
    /// tensor).
    pub fn q_values_i64(&self, states: &[i64], dims: &[usize]) -> Result<Tensor> {
        self.check_host(DType::I64, states.len(), dims)?;
        let t = Tensor::from_slice(states, dims, &Device::Cpu).map_err(|e| Error::tensor("states", e))?;
        self.q_values(&t)
    }

    /// [`Self::check_shape`] for host states of `dtype`, whose `len`
    /// values must fill `dims`.
    fn check_host(&self, dtype: DType, len: usize, dims: &[usize]) -> Result<()> {
        let count = dims.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
        if count != Some(len) {
            return Err(Error::input(
                "states",
                format!("{len} values do not fill the shape {dims:?}"),
            ));
        }
        self.check_shape(dtype, dims)
    }

    /// The same Q-values computed one policy at a time, as a user of a
    /// per-model engine would: the baseline `bench --policies` compares
    /// the batched pass against.
    pub fn q_values_sequential(&self, states: &Tensor) -> Result<Tensor> {
        let states = self.check(states, self.settings.checks)?;
        match &self.form {
            SetForm::Stacked { networks, .. } | SetForm::Separate(networks) => run_each(networks, &states),
            SetForm::Shared { network, views } => {
                let per = views
                    .iter()
                    .map(|v| network.forward(&v.apply(&states)?))
                    .collect::<Result<Vec<_>>>()?;
                Tensor::stack(&per, 1).map_err(|e| Error::tensor("stacking Q-values", e))
            }
            SetForm::MultiHead { .. } | SetForm::Tabular(_) => self.q_values(&states),
        }
    }

    /// The set's legibility head, with `alpha` overridden when given.
    pub fn head(&self, alpha: Option<f64>) -> Result<LegibilityHead> {
        match alpha {
            Some(a) => LegibilityHead::new(self.settings.head.observer(), a),
            None => Ok(self.settings.head),
        }
    }

    /// Run `head` on Q-values `q` `[B, C, A]` from this set for the pursued
    /// policies, with the observer's prior from the set file.
    pub fn legibility(
        &self,
        q: &Tensor,
        pursued: &[usize],
        head: &LegibilityHead,
    ) -> Result<LegibilityOutput> {
        let inputs = LegibilityInputs::new(q, pursued);
        match &self.settings.prior {
            None => head.compute(&inputs),
            Some(p) => {
                let b = q.dims().first().copied().unwrap_or(0);
                let prior = Tensor::new(
                    p.iter().map(|&x| x as f32).collect::<Vec<_>>().as_slice(),
                    q.device(),
                )
                .and_then(|t| t.unsqueeze(0)?.repeat((b, 1)))
                .map_err(|e| Error::tensor("the set's prior", e))?;
                head.compute(&inputs.prior(Prior::Probs(&prior)))
            }
        }
    }

    /// Check dtype and shape of a batch of states and move it to the device.
    fn check(&self, states: &Tensor, check: StateCheck) -> Result<Tensor> {
        self.check_shape(states.dtype(), states.dims())?;
        check.check_tensor(states)?;
        let states = states
            .to_device(&self.device)
            .map_err(|e| Error::tensor("moving states to the device", e))?;
        match self.form {
            SetForm::Tabular(_) => Ok(states),
            // Channel-last frames become channel-first here, once for
            // every front end (CLI, server, Python).
            _ => self.state.adapt(&states),
        }
    }

    /// States of `dtype` and shape `dims` are what the set takes: `[B,
    /// ..state]` of its dtype (or a frame state's channel-last `[B, H, W,
    /// C]`, see [`StateSpec::layout_of`]; a tabular set checks its own),
    /// `B > 0`.
    fn check_shape(&self, dtype: DType, dims: &[usize]) -> Result<()> {
        let want = &self.state;
        let dims_ok = dims
            .split_first()
            .is_some_and(|(_, row)| want.layout_of(row).is_some());
        let tabular = matches!(self.form, SetForm::Tabular(_));
        if !tabular && (!dims_ok || dtype != want.dtype) {
            return Err(Error::input(
                "states",
                format!(
                    "set '{}' takes states {want}{}, got {dtype:?} {dims:?}",
                    self.name,
                    want.channels_last_text()
                ),
            ));
        }
        if dims.first().copied().unwrap_or(0) == 0 {
            return Err(Error::input("states", "the batch is empty"));
        }
        Ok(())
    }
}

/// States whose views a shared-network set builds in one piece.
const VIEW_CHUNK_STATES: usize = 16;

fn run_each(nets: &[Box<dyn QNetwork>], states: &Tensor) -> Result<Tensor> {
    let qs = nets
        .iter()
        .map(|n| n.forward(states))
        .collect::<Result<Vec<_>>>()?;
    Tensor::stack(&qs, 1).map_err(|e| Error::tensor("stacking Q-values", e))
}
