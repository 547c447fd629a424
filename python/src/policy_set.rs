//! `legible.PolicySet`: a policy set loaded in-process, its Q-values and
//! legible actions for numpy states.

use std::path::PathBuf;
use std::sync::Arc;

use candle_core::Device;
use legible_head::{LegibilityInputs, ObserverModel, Prior};
use legible_policy::{ActRows, PolicySet, RowPrior, States};
use numpy::PyUntypedArrayMethods;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

use crate::act::ActResult;
use crate::arrays;
use crate::errors::{engine, LegibleTypeError, LegibleValueError};
use crate::set::PyPolicySet;

/// Paths from a str, a path-like or a list of either.
fn paths(obj: &Bound<'_, PyAny>) -> PyResult<Vec<PathBuf>> {
    if let Ok(list) = obj.cast::<PyList>() {
        return list.iter().map(|p| p.extract::<PathBuf>()).collect();
    }
    if let Ok(t) = obj.cast::<PyTuple>() {
        return t.iter().map(|p| p.extract::<PathBuf>()).collect();
    }
    obj.extract::<PathBuf>()
        .map(|p| vec![p])
        .map_err(|_| LegibleTypeError::new_err("path must be a str, an os.PathLike or a list of them"))
}

#[pymethods]
impl PyPolicySet {
    /// Load a policy set: a set file (``.toml``, see the README's "Policy
    /// sets"), or one or more model files: ONNX, safetensors, a torch.save
    /// state dict (CleanRL's .cleanrl_model) or an SB3 .zip, architectures
    /// inferred (one policy per file, named
    /// by the file's stem, with the default Boltzmann observer, tau 1, and
    /// alpha 1).
    ///
    /// Raises ``FileNotFoundError`` for a missing file and ``ValueError``
    /// for an invalid one, with the message the CLI prints.
    #[staticmethod]
    fn load(py: Python<'_>, path: &Bound<'_, PyAny>) -> PyResult<PyPolicySet> {
        let files = paths(path)?;
        if files.is_empty() {
            return Err(LegibleValueError::new_err("PolicySet.load: no files given"));
        }
        let set = engine(py, "PolicySet.load", || {
            crate::init_threads();
            PolicySet::load_models(&files, &Device::Cpu)
        })?;
        Ok(PyPolicySet { set: Arc::new(set) })
    }

    /// The set's name (the file's ``name``, or its stem).
    #[getter]
    fn name(&self) -> &str {
        self.set.name()
    }

    /// The policies' names, in the set's order (the C axis of every array).
    #[getter]
    fn names(&self) -> Vec<String> {
        self.set.policies().to_vec()
    }

    /// C, the number of policies.
    #[getter]
    fn num_policies(&self) -> usize {
        self.set.n_policies()
    }

    /// A, the number of actions.
    #[getter]
    fn num_actions(&self) -> usize {
        self.set.n_actions()
    }

    /// The shape of one state (without the batch axis).
    #[getter]
    fn state_shape<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        PyTuple::new(py, &self.set.state().dims)
    }

    /// The dtype states must have, as numpy names it (``"float32"``, ``"int64"``).
    #[getter]
    fn state_dtype(&self) -> &'static str {
        arrays::dtype_name(self.set.state().dtype)
    }

    /// The set file's legibility weight alpha.
    #[getter]
    fn alpha(&self) -> f64 {
        self.set.settings().head.alpha()
    }

    /// The set file's observer, as a dict (``{"kind": "boltzmann", "tau": 1.0}``).
    #[getter]
    fn observer<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        match self.set.settings().head.observer() {
            ObserverModel::Boltzmann { tau } => {
                d.set_item("kind", "boltzmann")?;
                d.set_item("tau", tau)?;
            }
            ObserverModel::EpsilonGreedy { eps } => {
                d.set_item("kind", "epsilon_greedy")?;
                d.set_item("eps", eps)?;
            }
            ObserverModel::Greedy => d.set_item("kind", "greedy")?,
        }
        Ok(d)
    }

    /// The set file's forgetting factor lambda of the sequential observer
    /// (1: none).
    #[getter]
    fn forgetting(&self) -> f64 {
        self.set.settings().forgetting
    }

    /// The observer's prior over the policies as natural-log probabilities,
    /// float64 ``[C]`` (``-inf`` for zero): the set file's ``prior``, or
    /// uniform. Every episode starts from it.
    #[getter]
    fn log_prior<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let c = self.set.n_policies();
        arrays::array(py, self.prior_belief()?.log_p, &[c])
    }

    /// How the set runs its policies (``"separate networks, stacked into
    /// one pass"``, ``"Q-tables"``, ...), as ``legible serve``'s metadata says.
    #[getter]
    fn form(&self) -> &'static str {
        self.set.form().describe()
    }

    /// Every policy's Q-values for ``states`` (``[B, *state_shape]``, or one
    /// state ``state_shape``), float32 ``[C, B, A]`` (``[C, A]`` for one
    /// state). A C-contiguous array of the set's dtype is read in place.
    /// NaN or infinite states raise ``ValueError`` unless
    /// ``allow_non_finite=True``.
    #[pyo3(signature = (states, allow_non_finite=false))]
    fn q_values<'py>(
        &self,
        py: Python<'py>,
        states: &Bound<'py, PyAny>,
        allow_non_finite: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let s = self.states(states)?;
        let (b, c, a) = (s.dims[0], self.set.n_policies(), self.set.n_actions());
        let (view, dims) = (s.data.view()?, &s.dims);
        let q = engine(py, "PolicySet.q_values", || {
            let q = self.q_tensor(view, dims, allow_non_finite)?;
            Ok::<_, legible_policy::Error>(arrays::policy_major(&arrays::tensor_f32(&q)?, (b, c, a)))
        })?;
        let dims = if s.single { vec![c, a] } else { vec![c, b, a] };
        arrays::array(py, q, &dims)
    }

    /// What each policy's row of :meth:`q_values` holds, in the set's
    /// order: ``"q_values"`` for a Q-network, ``"log_probs"`` for an
    /// actor-critic policy (PPO, A2C, an ONNX export of logits), whose
    /// ``log pi(a | s)`` stands in for Q.
    #[getter]
    fn outputs(&self) -> Vec<&'static str> {
        self.set
            .outputs()
            .iter()
            .map(|o| match o {
                legible_nets::Outputs::QValues => "q_values",
                legible_nets::Outputs::LogProbs => "log_probs",
            })
            .collect()
    }

    /// Every policy's value head ``V(s)`` for ``states``, float32 ``[C, B]``
    /// (``[C]`` for one state), NaN for a policy without one (a Q-network);
    /// ``None`` when no policy of the set has a value head.
    fn values<'py>(
        &self,
        py: Python<'py>,
        states: &Bound<'py, PyAny>,
    ) -> PyResult<Option<Bound<'py, PyAny>>> {
        if !self.set.has_values() {
            return Ok(None);
        }
        let s = self.states(states)?;
        let (b, c) = (s.dims[0], self.set.n_policies());
        let (view, dims) = (s.data.view()?, &s.dims);
        let v = engine(py, "PolicySet.values", || {
            let states = match view {
                crate::arrays::HostView::F32(x) => legible_policy::States::F32(x, dims),
                crate::arrays::HostView::I64(x) => legible_policy::States::I64(x, dims),
            };
            let v = self
                .set
                .values(states)?
                .ok_or_else(|| legible_policy::Error::argument("states", "the set has no value heads"))?;
            // [B, C] -> [C, B]
            Ok::<_, legible_policy::Error>(arrays::policy_major(&arrays::tensor_f32(&v)?, (b, c, 1)))
        })?;
        let dims = if s.single { vec![c] } else { vec![c, b] };
        arrays::array(py, v, &dims).map(Some)
    }

    /// The legible actions for ``states`` when the agent pursues ``policy``
    /// (a name or an index): ``argmax_a Q_R(pi_R, s, a) + alpha log
    /// P^H(pi_R | s, a)``.
    ///
    /// ``alpha`` and ``observer`` override the set file's (``observer``:
    /// ``"greedy"``, ``"boltzmann"``, ``"epsilon_greedy"`` or a dict such as
    /// ``{"kind": "boltzmann", "tau": 0.5}``). ``sample=tau`` draws each
    /// action from ``softmax(Q_leg / tau)`` instead (seeded by ``seed``).
    /// The observer's prior is the set file's (uniform by default), or
    /// ``log_prior``: natural-log probabilities, float64 ``[C]`` for every
    /// state or ``[B, C]`` one per state (a sequential observer's beliefs,
    /// as :meth:`observe` updates them). ``policy`` may also be a sequence
    /// of one name or index per state. NaN or infinite states raise
    /// ``ValueError`` unless ``allow_non_finite=True``.
    #[pyo3(signature = (states, policy, alpha=None, observer=None, sample=None, seed=None, allow_non_finite=false, log_prior=None))]
    // The keyword arguments are the Python API.
    #[allow(clippy::too_many_arguments)]
    fn act(
        &self,
        py: Python<'_>,
        states: &Bound<'_, PyAny>,
        policy: &Bound<'_, PyAny>,
        alpha: Option<f64>,
        observer: Option<&Bound<'_, PyAny>>,
        sample: Option<f64>,
        seed: Option<u64>,
        allow_non_finite: bool,
        log_prior: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<ActResult> {
        let s = self.states(states)?;
        let pursued = self.pursued_rows(policy, s.dims[0])?;
        let head = self.head(alpha, observer)?;
        let priors = log_prior
            .map(|p| self.beliefs(p, s.dims[0], "log_prior"))
            .transpose()?;
        let (single, view, dims) = (s.single, s.data.view()?, &s.dims);
        engine(py, "PolicySet.act", || {
            if let (arrays::HostView::F32(x), None, false) = (view, sample, allow_non_finite) {
                // One call for the Q-values and the head, on host slices
                // (PolicySet::act_rows), its buffers handed to the result.
                let log: Option<Vec<f64>> = priors
                    .as_ref()
                    .map(|bs| bs.iter().flat_map(|b| b.log_p.iter().copied()).collect());
                let prior = log.as_deref().map_or(RowPrior::Set, RowPrior::Log);
                let mut rows = ActRows::default();
                self.set
                    .act_rows(States::F32(x, dims), &pursued, prior, &head, &mut rows)?;
                return Ok(ActResult::from_rows(single, rows, &pursued));
            }
            let q = self.q_tensor(view, dims, allow_non_finite)?;
            let out = match &priors {
                None => self.set.legibility(&q, &pursued, &head)?,
                Some(b) => head.compute(&LegibilityInputs::new(&q, &pursued).prior(Prior::Beliefs(b)))?,
            };
            let actions = match sample {
                None => out.legible_action.clone(),
                Some(tau) => crate::sample(&out, tau, seed)?,
            };
            ActResult::new(single, arrays::tensor_f32(&q)?, &out, actions)
        })
    }

    /// The sequential observer's belief update, for beliefs the caller
    /// keeps (a server's episodes): each row's ``log_belief`` (natural-log
    /// probabilities, float64 ``[C]`` or ``[B, C]``) after observing
    /// ``actions`` (an int or int64 ``[B]``) taken in states whose Q-values
    /// are ``q_values`` (float32 ``[C, A]`` or ``[C, B, A]``, as
    /// :meth:`q_values` and :attr:`ActResult.q_values` give them):
    /// ``log P_t = lambda log P_{t-1} + log P^H(a_t | pi, s_t)``,
    /// renormalised. ``observer`` and ``forgetting`` (lambda) override the
    /// set file's. Returns the new log-beliefs, same shape; the inputs are
    /// not changed. :class:`Episode` does the same to the beliefs it holds.
    #[pyo3(signature = (log_belief, q_values, actions, observer=None, forgetting=None))]
    fn observe<'py>(
        &self,
        py: Python<'py>,
        log_belief: &Bound<'py, PyAny>,
        q_values: &Bound<'py, PyAny>,
        actions: &Bound<'py, PyAny>,
        observer: Option<&Bound<'py, PyAny>>,
        forgetting: Option<f64>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (c, a) = (self.set.n_policies(), self.set.n_actions());
        let q = arrays::borrow_as::<f32>(q_values, candle_core::DType::F32, "q_values")?;
        let q_dims = q.shape().to_vec();
        let (b, single) = match q_dims.as_slice() {
            [k, n] if *k == c && *n == a => (1, true),
            [k, rows, n] if *k == c && *n == a && *rows > 0 => (*rows, false),
            _ => {
                return Err(LegibleValueError::new_err(format!(
                    "q_values must have shape [{c}, {a}] (one state) or [{c}, B, {a}] for {c} policies \
                     and {a} actions, got {q_dims:?}"
                )))
            }
        };
        let taken: Vec<i64> = if let Ok(x) = actions.extract::<i64>() {
            vec![x; b]
        } else {
            let arr = arrays::borrow_as::<i64>(actions, candle_core::DType::I64, "actions")?;
            if arr.shape() != [b] {
                return Err(LegibleValueError::new_err(format!(
                    "actions must have shape [{b}] (one per state), got {:?}",
                    arr.shape()
                )));
            }
            arrays::slice(&arr)?.to_vec()
        };
        let belief_single =
            arrays::borrow_as::<f64>(log_belief, candle_core::DType::F64, "log_belief")?.ndim() == 1;
        let mut beliefs = self.beliefs(log_belief, b, "log_belief")?;
        let (seq, _) = self.sequential(self.head(None, observer)?, forgetting)?;
        let q = arrays::slice(&q)?;
        for (row, (belief, &act)) in beliefs.iter_mut().zip(&taken).enumerate() {
            let Some(act) = usize::try_from(act).ok().filter(|&x| x < a) else {
                return Err(LegibleValueError::new_err(format!(
                    "actions: row {row}: action {act} out of range for {a} actions"
                )));
            };
            // Policy-major [C, B, A] -> this row's [C, A].
            let mut row_q = Vec::with_capacity(c * a);
            for pi in 0..c {
                row_q.extend_from_slice(&q[(pi * b + row) * a..][..a]);
            }
            seq.observe(belief, &row_q, a, act).map_err(|e| {
                LegibleValueError::new_err(format!("row {row}: {}", legible_core::error::chain(&e)))
            })?;
        }
        let out: Vec<f64> = beliefs.into_iter().flat_map(|bl| bl.log_p).collect();
        let dims = if single && belief_single {
            vec![c]
        } else {
            vec![b, c]
        };
        arrays::array(py, out, &dims)
    }

    /// A sequential observer for ``n`` episodes at once (one belief each,
    /// starting from the set's prior): see :class:`Episode`.
    #[pyo3(signature = (policy, alpha=None, observer=None, n=1, forgetting=None))]
    fn episode(
        slf: &Bound<'_, Self>,
        policy: &Bound<'_, PyAny>,
        alpha: Option<f64>,
        observer: Option<&Bound<'_, PyAny>>,
        n: usize,
        forgetting: Option<f64>,
    ) -> PyResult<crate::episode::Episode> {
        crate::episode::Episode::new(slf.get(), policy, alpha, observer, n, forgetting)
    }

    /// An SB3-style agent pursuing ``policy``: ``agent.predict(obs,
    /// deterministic=True) -> (action, None)``. With ``sequential=True`` it
    /// keeps one belief per environment (reset by ``episode_start``).
    #[pyo3(signature = (policy, alpha=None, observer=None, sequential=false, sample_tau=1.0))]
    fn agent(
        slf: &Bound<'_, Self>,
        policy: &Bound<'_, PyAny>,
        alpha: Option<f64>,
        observer: Option<&Bound<'_, PyAny>>,
        sequential: bool,
        sample_tau: f64,
    ) -> PyResult<crate::agent::Agent> {
        crate::agent::Agent::new(slf, policy, alpha, observer, sequential, sample_tau)
    }

    fn __repr__(&self) -> String {
        format!(
            "PolicySet(name={:?}, policies={:?}, num_actions={}, state_shape={:?}, state_dtype={:?})",
            self.set.name(),
            self.set.policies(),
            self.set.n_actions(),
            self.set.state().dims,
            arrays::dtype_name(self.set.state().dtype)
        )
    }

    fn __len__(&self) -> usize {
        self.set.n_policies()
    }
}
