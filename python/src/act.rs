//! What `act` and `Episode.step` return: the legible action per state and
//! what the observer makes of it. Arrays are made when read, so a loop that
//! only reads `actions` pays for one small array per step.

use legible_head::{LegibilityOutput, LegibilityRows};
use legible_policy::ActRows;
use pyo3::prelude::*;

use crate::arrays::array;

/// The result of `PolicySet.act` / `Episode.step` for B states (or one).
///
/// Attributes (for one state given without a batch axis, the batch axis is
/// dropped and actions are ints):
///
/// - ``actions``: the legible actions, int64 ``[B]``;
/// - ``greedy_actions``: ``argmax_a Q_R(pi_R, s, a)``, int64 ``[B]``;
/// - ``posterior``: ``P^H(pi | s, a)`` for the action taken, float32 ``[B, C]``;
/// - ``posterior_greedy``: the same for the greedy action, float32 ``[B, C]``;
/// - ``legibility``: ``P^H(pi_R | s, a)`` for the action taken, float32 ``[B]``;
/// - ``q_values``: every policy's Q-values, float32 ``[C, B, A]``;
/// - ``q_legible``: ``Q_R(pi_R) + alpha log P^H(pi_R | s, a)``, float32 ``[B, A]``;
/// - ``posteriors``: ``P^H(pi | s, a)`` for every candidate action, float32 ``[B, C, A]``.
#[pyclass(module = "legible", name = "ActResult", frozen)]
pub struct ActResult {
    single: bool,
    b: usize,
    c: usize,
    a: usize,
    actions: Vec<u32>,
    greedy: Vec<u32>,
    posterior: Vec<f32>,
    posterior_greedy: Vec<f32>,
    legibility: Vec<f32>,
    /// `[B, C, A]`, the engine's order.
    q: Vec<f32>,
    q_leg: Vec<f32>,
    /// `P^H(pi | s, a)` for every action, `[B, C, A]` (the head's order).
    posteriors: Vec<f32>,
}

impl ActResult {
    /// From the head's output for Q-values `q` `[B, C, A]` and the actions
    /// taken (the legible ones, or sampled).
    pub fn new(
        single: bool,
        q: Vec<f32>,
        out: &LegibilityOutput,
        actions: Vec<u32>,
    ) -> legible_policy::Result<ActResult> {
        let post = crate::arrays::tensor_f32(&out.posterior)?;
        let q_leg = crate::arrays::tensor_f32(&out.q_leg)?;
        let dims = out
            .posterior
            .dims3()
            .map_err(|e| legible_policy::Error::tensor("posterior", e))?;
        let greedy = out.greedy_action.clone();
        Ok(Self::from_parts(
            single,
            dims,
            q,
            post,
            q_leg,
            greedy,
            &out.pursued,
            actions,
        ))
    }

    /// From a [`PolicySet::act_rows`](legible_policy::PolicySet::act_rows)
    /// call's buffers, taken over as they are (no copy, no tensor): the
    /// legible actions are the ones taken.
    pub fn from_rows(single: bool, rows: ActRows, pursued: &[usize]) -> ActResult {
        let ActRows { dims, q_values, head } = rows;
        let LegibilityRows {
            posterior,
            q_leg,
            legible_action,
            greedy_action,
            ..
        } = head;
        Self::from_parts(
            single,
            dims,
            q_values,
            posterior,
            q_leg,
            greedy_action,
            pursued,
            legible_action,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn from_parts(
        single: bool,
        (b, c, a): (usize, usize, usize),
        q: Vec<f32>,
        post: Vec<f32>,
        q_leg: Vec<f32>,
        greedy: Vec<u32>,
        pursued: &[usize],
        actions: Vec<u32>,
    ) -> ActResult {
        let pick = |acts: &[u32]| -> Vec<f32> {
            let mut v = Vec::with_capacity(b * c);
            for (row, &act) in acts.iter().enumerate() {
                for pi in 0..c {
                    v.push(post[(row * c + pi) * a + act as usize]);
                }
            }
            v
        };
        let posterior = pick(&actions);
        let posterior_greedy = pick(&greedy);
        let legibility = pursued
            .iter()
            .enumerate()
            .map(|(row, &pi)| posterior[row * c + pi])
            .collect();
        ActResult {
            single,
            b,
            c,
            a,
            actions,
            greedy,
            posterior,
            posterior_greedy,
            legibility,
            q,
            q_leg,
            posteriors: post,
        }
    }

    /// The actions taken, for the caller's own bookkeeping.
    pub fn taken(&self) -> &[u32] {
        &self.actions
    }

    fn batch_dims(&self, rest: &[usize]) -> Vec<usize> {
        let mut d = if self.single { vec![] } else { vec![self.b] };
        d.extend_from_slice(rest);
        d
    }

    fn ints<'py>(&self, py: Python<'py>, v: &[u32]) -> PyResult<Bound<'py, PyAny>> {
        if self.single {
            return Ok(v[0].into_pyobject(py)?.into_any());
        }
        array(py, v.iter().map(|&x| x as i64).collect(), &[self.b])
    }
}

#[pymethods]
impl ActResult {
    /// The legible actions, int64 ``[B]`` (an int for one state).
    #[getter]
    fn actions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.ints(py, &self.actions)
    }

    /// The greedy actions ``argmax_a Q_R(pi_R, s, a)``, int64 ``[B]``.
    #[getter]
    fn greedy_actions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.ints(py, &self.greedy)
    }

    /// ``P^H(pi | s, a)`` over the C policies for the action taken, ``[B, C]``.
    #[getter]
    fn posterior<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        array(py, self.posterior.clone(), &self.batch_dims(&[self.c]))
    }

    /// ``P^H(pi | s, a)`` for the greedy action, ``[B, C]``.
    #[getter]
    fn posterior_greedy<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        array(py, self.posterior_greedy.clone(), &self.batch_dims(&[self.c]))
    }

    /// ``P^H(pi_R | s, a)`` for the action taken, ``[B]``.
    #[getter]
    fn legibility<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        if self.single {
            return Ok(self.legibility[0].into_pyobject(py)?.into_any());
        }
        array(py, self.legibility.clone(), &[self.b])
    }

    /// Every policy's Q-values, ``[C, B, A]``.
    #[getter]
    fn q_values<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let (b, c, a) = (self.b, self.c, self.a);
        let v = crate::arrays::policy_major(&self.q, (b, c, a));
        let dims = if self.single { vec![c, a] } else { vec![c, b, a] };
        array(py, v, &dims)
    }

    /// ``Q_R(pi_R, s, a) + alpha log P^H(pi_R | s, a)``, ``[B, A]``.
    #[getter]
    fn q_legible<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        array(py, self.q_leg.clone(), &self.batch_dims(&[self.a]))
    }

    /// ``P^H(pi | s, a)`` for every candidate action ``a``, ``[B, C, A]``
    /// (each ``[b, :, a]`` sums to 1): what an observer would infer from
    /// any action, not only the one taken.
    #[getter]
    fn posteriors<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        array(py, self.posteriors.clone(), &self.batch_dims(&[self.c, self.a]))
    }

    fn __len__(&self) -> usize {
        self.b
    }

    fn __repr__(&self) -> String {
        if self.single {
            format!(
                "ActResult(action={}, greedy_action={}, legibility={:.4})",
                self.actions[0], self.greedy[0], self.legibility[0]
            )
        } else {
            format!(
                "ActResult(batch={}, policies={}, actions={})",
                self.b, self.c, self.a
            )
        }
    }
}
