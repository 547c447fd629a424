//! `legible.Episode`: the sequential observer, one belief per running
//! episode, updated with every action taken.

use std::sync::Mutex;

use legible_head::{Belief, SequentialObserver};
use legible_policy::{ActRows, RowPrior, States};
use pyo3::prelude::*;

use crate::act::ActResult;
use crate::arrays;
use crate::errors::{engine, LegibleValueError};
use crate::set::PyPolicySet;

/// The sequential observer for ``n`` episodes at once: each step's legible
/// action is computed against that episode's current belief over the
/// policies (the prior ``P^H(pi)``), and the belief is then updated with the
/// action taken (``log P_t = lambda log P_{t-1} + log P^H(a_t | pi, s_t)``,
/// renormalised; ``lambda`` is ``forgetting``, 1 by default).
///
/// Made by :meth:`PolicySet.episode`. ``step(states)`` takes ``n`` states
/// (one per episode; a single state when ``n`` is 1), ``reset()`` starts
/// every episode (or one, ``reset(i)``) again from the prior, ``belief`` is
/// the current ``P_t(pi)``, float64 ``[n, C]`` (``[C]`` for ``n = 1``).
#[pyclass(module = "legible", name = "Episode", frozen)]
pub struct Episode {
    set: PyPolicySet,
    pursued: usize,
    observer: SequentialObserver,
    prior: Belief,
    beliefs: Mutex<Vec<Belief>>,
}

impl Episode {
    pub fn new(
        set: &PyPolicySet,
        policy: &Bound<'_, PyAny>,
        alpha: Option<f64>,
        observer: Option<&Bound<'_, PyAny>>,
        n: usize,
        forgetting: Option<f64>,
    ) -> PyResult<Episode> {
        if n == 0 {
            return Err(LegibleValueError::new_err("episode: n must be at least 1"));
        }
        let pursued = set.policy_index(policy)?;
        let (observer, prior) = set.sequential(set.head(alpha, observer)?, forgetting)?;
        Ok(Episode {
            set: PyPolicySet { set: set.set.clone() },
            pursued,
            observer,
            beliefs: Mutex::new(vec![prior.clone(); n]),
            prior,
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<Belief>> {
        // A panic while held is caught and reported; the beliefs are whole.
        self.beliefs.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[pymethods]
impl Episode {
    /// The legible actions for one state per episode, then every belief
    /// updated with its episode's action. Returns an :class:`ActResult`
    /// whose ``posterior`` is the observer's belief after this step's
    /// evidence under the step's prior.
    fn step(&self, py: Python<'_>, states: &Bound<'_, PyAny>) -> PyResult<ActResult> {
        let s = self.set.states(states)?;
        let n = self.lock().len();
        if s.dims[0] != n {
            return Err(LegibleValueError::new_err(format!(
                "step: {} states for {n} episodes (give one state per episode)",
                s.dims[0]
            )));
        }
        let (single, view, dims) = (s.single, s.data.view()?, &s.dims);
        engine(py, "Episode.step", || {
            let mut beliefs = self.lock();
            if let arrays::HostView::F32(x) = view {
                // The act on host slices (PolicySet::act_rows) against the
                // beliefs, then each belief's update on its row of Q-values.
                let (c, a) = (self.set.set.n_policies(), self.set.set.n_actions());
                let log: Vec<f64> = beliefs.iter().flat_map(|b| b.log_p.iter().copied()).collect();
                let pursued = vec![self.pursued; n];
                let mut rows = ActRows::default();
                self.set.set.act_rows(
                    States::F32(x, dims),
                    &pursued,
                    RowPrior::Log(&log),
                    self.observer.head(),
                    &mut rows,
                )?;
                for (row, belief) in beliefs.iter_mut().enumerate() {
                    let q = &rows.q_values[row * c * a..(row + 1) * c * a];
                    let act = rows.head.legible_action[row] as usize;
                    self.observer.observe(belief, q, a, act)?;
                }
                return Ok(ActResult::from_rows(single, rows, &pursued));
            }
            let q = self.set.q_tensor(view, dims, false)?;
            let pursued = vec![self.pursued; n];
            let out = self.observer.legibility(&q, None, &pursued, &beliefs)?;
            let actions = out.legible_action.clone();
            let taken: Vec<usize> = actions.iter().map(|&a| a as usize).collect();
            self.observer.observe_batch(&mut beliefs, &q, &taken)?;
            ActResult::new(single, arrays::tensor_f32(&q)?, &out, actions)
        })
    }

    /// Start every episode again from the prior, or only episode ``index``.
    #[pyo3(signature = (index=None))]
    fn reset(&self, index: Option<usize>) -> PyResult<()> {
        let mut beliefs = self.lock();
        match index {
            None => beliefs.iter_mut().for_each(|b| *b = self.prior.clone()),
            Some(i) if i < beliefs.len() => beliefs[i] = self.prior.clone(),
            Some(i) => {
                return Err(LegibleValueError::new_err(format!(
                    "reset: episode {i} is out of range for {} episodes",
                    beliefs.len()
                )))
            }
        }
        Ok(())
    }

    /// The current belief ``P_t(pi)`` over the policies, float64 ``[n, C]``
    /// (``[C]`` for one episode).
    #[getter]
    fn belief<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let beliefs = self.lock();
        let c = self.set.set.n_policies();
        let v: Vec<f64> = beliefs.iter().flat_map(|b| b.probs()).collect();
        let dims = if beliefs.len() == 1 {
            vec![c]
        } else {
            vec![beliefs.len(), c]
        };
        arrays::array(py, v, &dims)
    }

    /// The number of episodes this observer follows.
    #[getter]
    fn num_episodes(&self) -> usize {
        self.lock().len()
    }

    /// The pursued policy's name.
    #[getter]
    fn policy(&self) -> String {
        self.set.set.policies()[self.pursued].clone()
    }

    /// The legibility weight alpha in use.
    #[getter]
    fn alpha(&self) -> f64 {
        self.observer.head().alpha()
    }

    fn __repr__(&self) -> String {
        format!(
            "Episode(policy={:?}, alpha={}, episodes={})",
            self.set.set.policies()[self.pursued],
            self.observer.head().alpha(),
            self.lock().len()
        )
    }
}
