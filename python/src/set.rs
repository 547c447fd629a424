//! The policy set behind `legible.PolicySet` and what the Python classes
//! that hold one (`PolicySet`, `Episode`, `Agent`) share: state conversion,
//! the Q-values call, the head and the sequential observer. The Python
//! methods are in `policy_set.rs`, `episode.rs` and `agent.rs`, each using
//! this module; none of them uses another.

use std::sync::Arc;

use candle_core::Tensor;
use legible_head::{Belief, LegibilityHead, ObserverModel, SequentialObserver};
use legible_policy::{PolicySet, Query, SetForm};
use numpy::PyUntypedArrayMethods;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

use crate::arrays::{self, Borrowed, HostView};
use crate::errors::{to_py, LegibleTypeError, LegibleValueError};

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
    ) -> legible_policy::Result<Tensor> {
        let check = self.set.state_check().or(legible_policy::StateCheck {
            allow_non_finite,
            allow_inexact: false,
        });
        match states {
            HostView::F32(x) => self.set.q_values_with(
                legible_policy::States::F32(x, dims),
                Query {
                    check: Some(check),
                    ..Query::default()
                },
            ),
            HostView::I64(x) => self.set.q_values(legible_policy::States::I64(x, dims)),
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

    /// The pursued policy of each of `b` rows: one name or index for every
    /// row, or a sequence (list, tuple, numpy array) of one per row.
    pub(crate) fn pursued_rows(&self, policy: &Bound<'_, PyAny>, b: usize) -> PyResult<Vec<usize>> {
        if policy.is_instance_of::<PyString>() || policy.extract::<i64>().is_ok() {
            return Ok(vec![self.policy_index(policy)?; b]);
        }
        let Ok(items) = policy.try_iter() else {
            return Err(LegibleTypeError::new_err(
                "policy must be a policy name (str), an index (int) or a sequence of one per state",
            ));
        };
        let mut out = Vec::with_capacity(b);
        for (row, item) in items.enumerate() {
            let item = item?;
            out.push(self.policy_index(&item).map_err(|e| {
                let msg = e.value(policy.py()).to_string();
                if e.is_instance_of::<LegibleTypeError>(policy.py()) {
                    LegibleTypeError::new_err(format!("policy[{row}]: {msg}"))
                } else {
                    LegibleValueError::new_err(format!("policy[{row}]: {msg}"))
                }
            })?);
        }
        if out.len() != b {
            return Err(LegibleValueError::new_err(format!(
                "policy: {} policies for {b} states (give one, or one per state)",
                out.len()
            )));
        }
        Ok(out)
    }

    /// The set's prior as a belief (uniform when the set file has none),
    /// the belief every episode starts from.
    pub(crate) fn prior_belief(&self) -> PyResult<Belief> {
        match &self.set.settings().prior {
            Some(p) => Belief::from_probs(p).map_err(to_py),
            None => Ok(Belief::uniform(self.set.n_policies())),
        }
    }

    /// `[C]` or `[B, C]` float64 log-probabilities as `b` beliefs, each
    /// checked; `what` names the argument in errors.
    pub(crate) fn beliefs(&self, obj: &Bound<'_, PyAny>, b: usize, what: &str) -> PyResult<Vec<Belief>> {
        let c = self.set.n_policies();
        let arr = arrays::borrow_as::<f64>(obj, candle_core::DType::F64, what)?;
        let dims = arr.shape().to_vec();
        let values = arrays::slice(&arr)?;
        let rows: Vec<&[f64]> = match dims.as_slice() {
            [n] if *n == c => vec![values; b],
            [n, k] if *n == b && *k == c => values.chunks(c).collect(),
            _ => {
                return Err(LegibleValueError::new_err(format!(
                    "{what} must have shape [{c}] (every state) or [{b}, {c}] (one per state) \
                     for {c} policies, got {dims:?}"
                )))
            }
        };
        rows.into_iter()
            .enumerate()
            .map(|(row, lp)| {
                let belief = Belief { log_p: lp.to_vec() };
                match belief.problem(c) {
                    None => Ok(belief),
                    Some(why) => Err(LegibleValueError::new_err(format!("{what}: row {row}: {why}"))),
                }
            })
            .collect()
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
        Ok((observer, self.prior_belief()?))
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
