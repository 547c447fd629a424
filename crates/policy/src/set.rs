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
use crate::error::{Error, Result};
use legible_core::arrays;
use legible_core::engine::chunks::forward_in_chunks;
use legible_head::{LegibilityHead, LegibilityInputs, LegibilityOutput, Prior};

/// How the set computes its Q-values (the four forms of the set file).
/// Every `Vec` with one entry per policy is in policy order.
#[derive(Debug)]
pub enum SetForm {
    /// One network per policy, same architecture: stacked into one pass.
    /// The networks stay for [`Query::one_policy_at_a_time`].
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
    /// What each of the `c` policies' columns of the Q tensor holds.
    pub(crate) fn outputs(&self, c: usize) -> Vec<legible_nets::Outputs> {
        match self {
            SetForm::Stacked { networks, .. } | SetForm::Separate(networks) => {
                networks.iter().map(|n| n.outputs()).collect()
            }
            SetForm::Shared { network, .. } | SetForm::MultiHead { network, .. } => {
                vec![network.outputs(); c]
            }
            SetForm::Tabular(_) => vec![legible_nets::Outputs::QValues; c],
        }
    }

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
    pub(crate) outputs: Vec<legible_nets::Outputs>,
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

    /// What each policy's column of [`Self::q_values`] holds: Q-values, or
    /// an actor-critic policy's `log pi(a | s)`
    /// ([`Outputs::LogProbs`](legible_nets::Outputs::LogProbs)).
    pub fn outputs(&self) -> &[legible_nets::Outputs] {
        &self.outputs
    }

    /// Whether any policy has a value head ([`Self::values`] gives `Some`).
    pub fn has_values(&self) -> bool {
        match &self.form {
            SetForm::Stacked { networks, .. } | SetForm::Separate(networks) => {
                networks.iter().any(|n| n.has_values())
            }
            _ => false,
        }
    }

    /// The value heads' `V(s)` of every policy, `[B, C]` f32, for states as
    /// [`Self::q_values`] takes them (a tensor; host f32 states through
    /// [`States`]); NaN in the columns of policies without a value head (a
    /// Q-network, an ONNX export of logits). `None` when no policy has one.
    pub fn values<'a>(&self, states: impl Into<States<'a>>) -> Result<Option<Tensor>> {
        if !self.has_values() {
            return Ok(None);
        }
        let (SetForm::Stacked { networks, .. } | SetForm::Separate(networks)) = &self.form else {
            return Ok(None);
        };
        let owned;
        let states = match states.into() {
            States::Tensor(t) => t,
            States::F32(x, dims) => {
                self.check_host(DType::F32, x.len(), dims)?;
                owned = Tensor::from_slice(x, dims, &Device::Cpu).map_err(|e| Error::tensor("states", e))?;
                &owned
            }
            States::I64(x, dims) => {
                self.check_host(DType::I64, x.len(), dims)?;
                owned = Tensor::from_slice(x, dims, &Device::Cpu).map_err(|e| Error::tensor("states", e))?;
                &owned
            }
        };
        let states = self.check(states, self.settings.checks)?;
        let b = states.dims()[0];
        let cols = networks
            .iter()
            .map(|n| match n.values(&states)? {
                Some(v) => v
                    .to_dtype(DType::F32)
                    .map_err(|e| Error::tensor("values to f32", e)),
                None => Tensor::full(f32::NAN, b, states.device()).map_err(|e| Error::tensor("values", e)),
            })
            .collect::<Result<Vec<_>>>()?;
        Tensor::stack(&cols, 1)
            .map(Some)
            .map_err(|e| Error::tensor("stacking values", e))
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
    /// integer states `[B]` or `[B, 1]`): a tensor, or host values with
    /// their shape ([`States`]). Errors on another shape or dtype, an empty
    /// batch, or a non-finite state the set's [`StateCheck`] does not allow.
    pub fn q_values<'a>(&self, states: impl Into<States<'a>>) -> Result<Tensor> {
        self.q_values_with(states, Query::default())
    }

    /// [`Self::q_values`] with the query's options: another [`StateCheck`]
    /// than the set's own (a caller's per-call opt-in), or the policies run
    /// one at a time (the baseline `bench --policies` compares against).
    ///
    /// Host f32 states of a stacked set on the CPU are read in place (no
    /// copy into a tensor: what the Python package's zero-copy promise
    /// rests on); every other form copies host states into a tensor first.
    pub fn q_values_with<'a>(&self, states: impl Into<States<'a>>, query: Query) -> Result<Tensor> {
        let check = query.check.unwrap_or(self.settings.checks);
        match states.into() {
            States::Tensor(t) if query.one_policy_at_a_time => self.run_sequential(t, check),
            States::Tensor(t) => self.run_tensor(t, check),
            States::F32(x, dims) if !query.one_policy_at_a_time => self.run_f32(x, dims, check),
            States::F32(x, dims) => {
                self.check_host(DType::F32, x.len(), dims)?;
                let t = Tensor::from_slice(x, dims, &Device::Cpu).map_err(|e| Error::tensor("states", e))?;
                self.run_sequential(&t, check)
            }
            States::I64(x, dims) => {
                self.check_host(DType::I64, x.len(), dims)?;
                let t = Tensor::from_slice(x, dims, &Device::Cpu).map_err(|e| Error::tensor("states", e))?;
                match query.one_policy_at_a_time {
                    true => self.run_sequential(&t, check),
                    false => self.run_tensor(&t, check),
                }
            }
        }
    }

    fn run_tensor(&self, states: &Tensor, check: StateCheck) -> Result<Tensor> {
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

    /// Host f32 states `[B, ..state]`, row-major in `states` with `dims`
    /// their shape: a stacked set on the CPU reads them in place.
    fn run_f32(&self, states: &[f32], dims: &[usize], check: StateCheck) -> Result<Tensor> {
        self.check_host(DType::F32, states.len(), dims)?;
        check.check_f32(states)?;
        if let SetForm::Stacked { stacked, .. } = &self.form {
            if let Some(q) = stacked.forward_host(states, dims[0], &self.device)? {
                return Ok(q);
            }
        }
        let t = Tensor::from_slice(states, dims, &Device::Cpu).map_err(|e| Error::tensor("states", e))?;
        // Checked above.
        self.run_tensor(
            &t,
            StateCheck {
                allow_non_finite: true,
                ..check
            },
        )
    }

    /// [`Self::check_shape`] for host states of `dtype`, whose `len`
    /// values must fill `dims`.
    pub(crate) fn check_host(&self, dtype: DType, len: usize, dims: &[usize]) -> Result<()> {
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
    /// per-model engine would ([`Query::one_policy_at_a_time`]).
    fn run_sequential(&self, states: &Tensor, check: StateCheck) -> Result<Tensor> {
        let states = self.check(states, check)?;
        match &self.form {
            SetForm::Stacked { networks, .. } | SetForm::Separate(networks) => run_each(networks, &states),
            SetForm::Shared { network, views } => {
                let per = views
                    .iter()
                    .map(|v| Ok(network.forward(&v.apply(&states)?)?))
                    .collect::<Result<Vec<_>>>()?;
                Tensor::stack(&per, 1).map_err(|e| Error::tensor("stacking Q-values", e))
            }
            SetForm::MultiHead { .. } | SetForm::Tabular(_) => self.run_tensor(&states, check),
        }
    }

    /// The set's legibility head, with `alpha` overridden when given.
    pub fn head(&self, alpha: Option<f64>) -> Result<LegibilityHead> {
        match alpha {
            Some(a) => Ok(LegibilityHead::new(self.settings.head.observer(), a)?),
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
            None => Ok(head.compute(&inputs)?),
            Some(p) => {
                let b = q.dims().first().copied().unwrap_or(0);
                let prior = Tensor::new(
                    p.iter().map(|&x| x as f32).collect::<Vec<_>>().as_slice(),
                    q.device(),
                )
                .and_then(|t| t.unsqueeze(0)?.repeat((b, 1)))
                .map_err(|e| Error::tensor("the set's prior", e))?;
                Ok(head.compute(&inputs.prior(Prior::Probs(&prior)))?)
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
            _ => Ok(self.state.adapt(&states)?),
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
        .map(|n| Ok(n.forward(states)?))
        .collect::<Result<Vec<_>>>()?;
    Tensor::stack(&qs, 1).map_err(|e| Error::tensor("stacking Q-values", e))
}

impl PolicySet {
    /// The checks [`Self::q_values`] applies to states.
    pub fn state_check(&self) -> StateCheck {
        self.settings.checks
    }

    /// Replace the checks [`Self::q_values`] applies (a front end's
    /// opt-in flags, or'ed with the file's with [`StateCheck::or`]).
    pub fn set_state_check(&mut self, check: StateCheck) {
        self.settings.checks = check;
    }

    /// `states`, any numeric dtype, converted to the dtype the set takes
    /// (i64 for a tabular set) under `check`: integers past 2^24 for an f32
    /// set, and values that are or become non-finite, refused unless it
    /// allows them; floats for an integer set must be integral.
    pub fn states_from(&self, states: Tensor, check: StateCheck) -> Result<Tensor> {
        let want = match self.form {
            SetForm::Tabular(_) => DType::I64,
            _ => self.state.dtype,
        };
        let have = states.dtype();
        if want == DType::F32 && have != DType::F32 {
            let flat = states.flatten_all().map_err(|e| Error::tensor("states", e))?;
            if have.is_float() {
                let v = flat
                    .to_dtype(DType::F64)
                    .and_then(|t| t.to_vec1::<f64>())
                    .map_err(|e| Error::tensor("states", e))?;
                check.check_f64_for_f32(&v)?;
            } else {
                let v = flat
                    .to_dtype(DType::I64)
                    .and_then(|t| t.to_vec1::<i64>())
                    .map_err(|e| Error::tensor("states", e))?;
                check.check_ints_for_f32(&v)?;
            }
        }
        Ok(arrays::coerce("states", states, want)?)
    }
}

/// The states a [`PolicySet::q_values`] query reads: a tensor, or values
/// the caller holds on the host with their shape (`[B, ..state]`,
/// row-major).
#[derive(Debug, Clone, Copy)]
pub enum States<'a> {
    /// A tensor of any device and numeric dtype the set takes.
    Tensor(&'a Tensor),
    /// f32 values and their shape.
    F32(&'a [f32], &'a [usize]),
    /// i64 values (a tabular set's indices, or integer states) and their shape.
    I64(&'a [i64], &'a [usize]),
}

impl<'a> From<&'a Tensor> for States<'a> {
    fn from(t: &'a Tensor) -> Self {
        States::Tensor(t)
    }
}

/// A [`PolicySet::q_values_with`] query's options; the default is what
/// [`PolicySet::q_values`] does.
#[derive(Debug, Clone, Copy, Default)]
pub struct Query {
    /// The checks states pass; `None`: the set's own ([`PolicySet::state_check`]).
    pub check: Option<StateCheck>,
    /// Run the policies one at a time instead of in one batched pass (the
    /// same values: the baseline a per-model engine gives).
    pub one_policy_at_a_time: bool,
}
