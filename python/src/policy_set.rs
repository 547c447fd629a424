//! `legible.PolicySet`: a policy set loaded in-process, its Q-values and
//! legible actions for numpy states.

use std::path::PathBuf;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use legible_head::{Belief, LegibilityHead, ObserverModel, SequentialObserver};
use legible_policy::{PolicySet, SetForm};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

use crate::act::ActResult;
use crate::arrays::{self, Borrowed, HostView};
use crate::errors::{engine, to_py, LegibleTypeError, LegibleValueError};

/// A set of C pretrained policies (Q-networks or Q-tables) answering, for a
/// batch of states, every policy's Q-values in one call, and the legible
/// action of a pursued policy with what an observer infers from it.
///
/// Load with :meth:`PolicySet.load`. Every method releases the GIL while the
/// engine runs, so several Python threads may share one set.
#[pyclass(module = "legible", name = "PolicySet", frozen)]
pub struct PyPolicySet {
    pub(crate) set: Arc<PolicySet>,
}

/// The states argument, borrowed, with its batch shape.
pub(crate) struct States<'py> {
    pub data: Borrowed<'py>,
    /// `[B, ...state]`, `B = 1` for a single state.
    pub dims: Vec<usize>,
    /// Given without a batch axis.
    pub single: bool,
}

impl PyPolicySet {
    /// Borrow `obj` as states of this set: `[B, ...state]` or one `[...state]`.
    pub(crate) fn states<'py>(&self, obj: &Bound<'py, PyAny>) -> PyResult<States<'py>> {
        let spec = self.set.state();
        let data = arrays::borrow(obj, spec.dtype, "states")?;
        let given = data.dims();
        let tabular = matches!(self.set.form(), SetForm::Tabular(_));
        // The spec decides the layouts it takes (channel-last frames too);
        // the set transposes them.
        let (dims, single) = if spec.layout_of(&given).is_some() && given.len() == spec.dims.len() {
            let mut d = vec![1];
            d.extend(&given);
            (d, true)
        } else if given
            .split_first()
            .is_some_and(|(_, row)| spec.layout_of(row).is_some())
        {
            (given, false)
        } else if tabular && matches!(given.as_slice(), [_, 1]) {
            (vec![given[0]], false)
        } else {
            return Err(LegibleValueError::new_err(format!(
                "states must have shape {} (a batch) or {} (one state) for set '{}', got {:?}",
                arrays::shape_text(Some("B"), &spec.dims),
                arrays::shape_text(None, &spec.dims),
                self.set.name(),
                given
            )));
        };
        if dims[0] == 0 {
            return Err(LegibleValueError::new_err("states: the batch is empty"));
        }
        Ok(States { data, dims, single })
    }

    /// Q-values `[B, C, A]` of borrowed states `[B, ...]` (read in place
    /// where the set can), as a tensor.
    /// NaN and infinite states are refused unless `allow_non_finite` (or
    /// the set file's `[checks]`) lets them through.
    pub(crate) fn q_tensor(
        &self,
        states: HostView<'_>,
        dims: &[usize],
        allow_non_finite: bool,
    ) -> legible_core::Result<Tensor> {
        let check = self.set.state_check().or(legible_policy::StateCheck {
            allow_non_finite,
            allow_inexact: false,
        });
        match states {
            HostView::F32(x) => self.set.q_values_f32_with(x, dims, check),
            HostView::I64(x) => self.set.q_values_i64(x, dims),
        }
    }

    /// The pursued policy, by name or index.
    pub(crate) fn policy_index(&self, policy: &Bound<'_, PyAny>) -> PyResult<usize> {
        if let Ok(name) = policy.extract::<String>() {
            return self.set.policy_index(&name).map_err(to_py);
        }
        if let Ok(i) = policy.extract::<i64>() {
            let c = self.set.n_policies();
            return usize::try_from(i).ok().filter(|&i| i < c).ok_or_else(|| {
                LegibleValueError::new_err(format!("policy index {i} is out of range for {c} policies"))
            });
        }
        Err(LegibleTypeError::new_err(
            "policy must be a policy name (str) or an index (int)",
        ))
    }

    /// A sequential observer over `head` (forgetting from the set file unless
    /// given) and the belief every episode starts from: the set's prior, or
    /// uniform.
    pub(crate) fn sequential(
        &self,
        head: LegibilityHead,
        forgetting: Option<f64>,
    ) -> PyResult<(SequentialObserver, Belief)> {
        let settings = self.set.settings();
        let observer =
            SequentialObserver::new(head, forgetting.unwrap_or(settings.forgetting)).map_err(to_py)?;
        let prior = match &settings.prior {
            Some(p) => Belief::from_probs(p).map_err(to_py)?,
            None => Belief::uniform(self.set.n_policies()),
        };
        Ok((observer, prior))
    }

    /// The set's head, with `alpha` and the observer overridden when given.
    pub(crate) fn head(
        &self,
        alpha: Option<f64>,
        observer: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<LegibilityHead> {
        let base = self.set.settings().head;
        let model = match observer {
            None => base.observer(),
            Some(o) => observer_model(o)?,
        };
        LegibilityHead::new(model, alpha.unwrap_or(base.alpha())).map_err(to_py)
    }
}

/// An observer from `"greedy"`, `{"kind": "boltzmann", "tau": 1.0}` or
/// `{"kind": "epsilon_greedy", "eps": 0.1}`.
fn observer_model(o: &Bound<'_, PyAny>) -> PyResult<ObserverModel> {
    let (kind, param) = if let Ok(kind) = o.extract::<String>() {
        (kind, None)
    } else if let Ok(d) = o.cast::<PyDict>() {
        let kind: String = d
            .get_item("kind")?
            .ok_or_else(|| LegibleValueError::new_err("observer: the dict needs a 'kind'"))?
            .extract()?;
        for key in d.keys() {
            let key: String = key.extract()?;
            if !matches!(key.as_str(), "kind" | "tau" | "eps") {
                return Err(LegibleValueError::new_err(format!(
                    "observer: unknown key '{key}' (expected kind, tau or eps)"
                )));
            }
        }
        let param = match kind.as_str() {
            "boltzmann" => d.get_item("tau")?,
            "epsilon_greedy" => d.get_item("eps")?,
            _ => None,
        };
        (kind, param.map(|p| p.extract::<f64>()).transpose()?)
    } else {
        return Err(LegibleTypeError::new_err(
            "observer must be 'greedy', 'boltzmann', 'epsilon_greedy' or a dict such as {'kind': 'boltzmann', 'tau': 1.0}",
        ));
    };
    let model = match kind.as_str() {
        "boltzmann" => ObserverModel::Boltzmann {
            tau: param.unwrap_or(1.0),
        },
        "epsilon_greedy" => ObserverModel::EpsilonGreedy {
            eps: param.unwrap_or(0.1),
        },
        "greedy" => ObserverModel::Greedy,
        other => {
            return Err(LegibleValueError::new_err(format!(
                "observer kind '{other}' is not one of boltzmann, epsilon_greedy, greedy"
            )))
        }
    };
    model.validate().map_err(to_py)?;
    Ok(model)
}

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
            Ok(arrays::policy_major(&arrays::tensor_f32(&q)?, (b, c, a)))
        })?;
        let dims = if s.single { vec![c, a] } else { vec![c, b, a] };
        arrays::array(py, q, &dims)
    }

    /// The legible actions for ``states`` when the agent pursues ``policy``
    /// (a name or an index): ``argmax_a Q_R(pi_R, s, a) + alpha log
    /// P^H(pi_R | s, a)``.
    ///
    /// ``alpha`` and ``observer`` override the set file's (``observer``:
    /// ``"greedy"``, ``"boltzmann"``, ``"epsilon_greedy"`` or a dict such as
    /// ``{"kind": "boltzmann", "tau": 0.5}``). ``sample=tau`` draws each
    /// action from ``softmax(Q_leg / tau)`` instead (seeded by ``seed``).
    /// The observer's prior is the set file's (uniform by default). NaN or
    /// infinite states raise ``ValueError`` unless ``allow_non_finite=True``.
    #[pyo3(signature = (states, policy, alpha=None, observer=None, sample=None, seed=None, allow_non_finite=false))]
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
    ) -> PyResult<ActResult> {
        let s = self.states(states)?;
        let pi = self.policy_index(policy)?;
        let head = self.head(alpha, observer)?;
        let (single, view, dims) = (s.single, s.data.view()?, &s.dims);
        engine(py, "PolicySet.act", || {
            let q = self.q_tensor(view, dims, allow_non_finite)?;
            let pursued = vec![pi; dims[0]];
            let out = self.set.legibility(&q, &pursued, &head)?;
            let actions = match sample {
                None => out.legible_action.clone(),
                Some(tau) => crate::sample(&out, tau, seed)?,
            };
            ActResult::new(single, arrays::tensor_f32(&q)?, &out, actions)
        })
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
