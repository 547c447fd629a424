//! `legible.Agent`: one pursued policy of a set behind stable-baselines3's
//! `predict` call, so code written for an SB3 model runs a legible agent.

use std::sync::Mutex;

use legible_head::{Belief, LegibilityHead, SequentialObserver};
use pyo3::prelude::*;

use crate::arrays;
use crate::errors::{engine, LegibleValueError};
use crate::set::PyPolicySet;

/// A legible agent pursuing one policy of a set, with SB3's
/// ``predict(observation, state=None, episode_start=None,
/// deterministic=False) -> (actions, state)``.
///
/// ``deterministic=True`` takes the legible action (the argmax of
/// ``Q_leg``); ``False`` samples from ``softmax(Q_leg / sample_tau)``. The
/// returned state is always ``None`` (there is no recurrent state). With
/// ``sequential=True`` the observer's belief is kept per environment row
/// and reset where ``episode_start`` is true, as SB3's vectorized
/// environments report it.
#[pyclass(module = "legible", name = "Agent", frozen)]
pub struct Agent {
    set: PyPolicySet,
    pursued: usize,
    head: LegibilityHead,
    sample_tau: f64,
    /// The sequential observer and its beliefs, one per environment.
    sequential: Option<(SequentialObserver, Belief, Mutex<Vec<Belief>>)>,
}

impl Agent {
    pub fn new(
        set: &Bound<'_, PyPolicySet>,
        policy: &Bound<'_, PyAny>,
        alpha: Option<f64>,
        observer: Option<&Bound<'_, PyAny>>,
        sequential: bool,
        sample_tau: f64,
    ) -> PyResult<Agent> {
        let set = set.get();
        if !(sample_tau.is_finite() && sample_tau > 0.0) {
            return Err(LegibleValueError::new_err(format!(
                "sample_tau must be finite and > 0, got {sample_tau}"
            )));
        }
        let pursued = set.policy_index(policy)?;
        let head = set.head(alpha, observer)?;
        let sequential = if sequential {
            let (obs, prior) = set.sequential(head, None)?;
            Some((obs, prior, Mutex::new(Vec::new())))
        } else {
            None
        };
        Ok(Agent {
            set: PyPolicySet { set: set.set.clone() },
            pursued,
            head,
            sample_tau,
            sequential,
        })
    }
}

#[pymethods]
impl Agent {
    /// SB3's call: the actions for ``observation`` (one observation or a
    /// batch ``[n_envs, ...]``) and ``None`` for the state. ``state`` is
    /// ignored; ``episode_start`` (bool ``[n_envs]``) resets the sequential
    /// observer's belief of those environments.
    #[pyo3(signature = (observation, state=None, episode_start=None, deterministic=false))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        observation: &Bound<'py, PyAny>,
        state: Option<&Bound<'py, PyAny>>,
        episode_start: Option<&Bound<'py, PyAny>>,
        deterministic: bool,
    ) -> PyResult<(Bound<'py, PyAny>, Py<PyAny>)> {
        let _ = state;
        let s = self.set.states(observation)?;
        let b = s.dims[0];
        let starts: Option<Vec<bool>> = match episode_start {
            None => None,
            Some(e) if e.is_none() => None,
            // An array of flags (a VecEnv's), or one flag.
            Some(e) => Some(match e.try_iter() {
                Ok(flags) => flags.map(|x| x?.is_truthy()).collect::<PyResult<Vec<bool>>>()?,
                Err(_) => vec![e.is_truthy()?],
            }),
        };
        if let Some(st) = &starts {
            if st.len() != b {
                return Err(LegibleValueError::new_err(format!(
                    "episode_start has {} entries for {b} observations",
                    st.len()
                )));
            }
        }
        let (view, dims) = (s.data.view()?, &s.dims);
        let (pursued, head, tau) = (self.pursued, self.head, self.sample_tau);
        let actions = engine(py, "Agent.predict", || {
            let q = self.set.q_tensor(view, dims, false)?;
            let pi = vec![pursued; b];
            let (out, seq) = match &self.sequential {
                None => (self.set.set.legibility(&q, &pi, &head)?, None),
                Some((obs, prior, beliefs)) => {
                    let mut beliefs = beliefs.lock().unwrap_or_else(|e| e.into_inner());
                    if beliefs.len() != b {
                        *beliefs = vec![prior.clone(); b];
                    }
                    if let Some(st) = &starts {
                        for (belief, _) in beliefs.iter_mut().zip(st).filter(|(_, &s)| s) {
                            *belief = prior.clone();
                        }
                    }
                    let out = obs.legibility(&q, None, &pi, &beliefs)?;
                    (out, Some((obs, beliefs)))
                }
            };
            let actions = if deterministic {
                out.legible_action.clone()
            } else {
                crate::sample(&out, tau, None)?
            };
            if let Some((obs, mut beliefs)) = seq {
                let taken: Vec<usize> = actions.iter().map(|&a| a as usize).collect();
                obs.observe_batch(&mut beliefs, &q, &taken)?;
            }
            Ok::<_, legible_policy::Error>(actions)
        })?;
        let v: Vec<i64> = actions.iter().map(|&a| a as i64).collect();
        let dims: &[usize] = if s.single { &[] } else { &[b] };
        Ok((arrays::array(py, v, dims)?, py.None()))
    }

    /// The pursued policy's name.
    #[getter]
    fn policy(&self) -> String {
        self.set.set.policies()[self.pursued].clone()
    }

    fn __repr__(&self) -> String {
        format!(
            "Agent(policy={:?}, alpha={}, sequential={})",
            self.set.set.policies()[self.pursued],
            self.head.alpha(),
            self.sequential.is_some()
        )
    }
}
