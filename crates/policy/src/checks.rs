//! What a policy set refuses to act on: non-finite states (NaN, +Inf,
//! -Inf), and integers an f32 input cannot hold exactly (beyond 2^24 in
//! magnitude), unless the caller opts in. Every front end shares these
//! checks: [`crate::PolicySet::q_values`] (a tensor or host values) applies the
//! set's own [`StateCheck`] (the file's `[checks]`, or what
//! [`crate::PolicySet::set_state_check`] made it), and [`crate::PolicySet::states_from`]
//! converts a caller's array to the set's dtype under the same rules.

use candle_core::{DType, Tensor};

use crate::error::{Error, Result};
use legible_core::arrays;
use legible_core::engine::host;

/// The largest integer magnitude every f32 holds exactly: past it,
/// neighbouring integers become one value.
pub const F32_EXACT_INT: i64 = 1 << 24;

/// Which state values a set lets through; the default refuses both kinds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateCheck {
    /// Let NaN and infinite states through to the networks.
    #[serde(default)]
    pub allow_non_finite: bool,
    /// Let integers beyond 2^24 in magnitude be converted to f32 (rounded).
    #[serde(default)]
    pub allow_inexact: bool,
}

impl StateCheck {
    /// What either check lets through.
    pub fn or(self, o: StateCheck) -> StateCheck {
        StateCheck {
            allow_non_finite: self.allow_non_finite || o.allow_non_finite,
            allow_inexact: self.allow_inexact || o.allow_inexact,
        }
    }

    /// Refuse the first non-finite value of `values`.
    pub fn check_f32(self, values: &[f32]) -> Result<()> {
        if self.allow_non_finite {
            return Ok(());
        }
        match values.iter().position(|v| !v.is_finite()) {
            Some(i) => Err(non_finite(i, values[i] as f64)),
            None => Ok(()),
        }
    }

    /// Refuse the first value of `values` that is not finite or that f32
    /// would make infinite.
    pub fn check_f64_for_f32(self, values: &[f64]) -> Result<()> {
        if self.allow_non_finite {
            return Ok(());
        }
        match values.iter().position(|&v| !(v as f32).is_finite()) {
            Some(i) => Err(non_finite(i, values[i])),
            None => Ok(()),
        }
    }

    /// Refuse the first integer of `values` that f32 cannot hold exactly.
    pub fn check_ints_for_f32(self, values: &[i64]) -> Result<()> {
        self.check_input_ints_for_f32("states", values)
    }

    /// [`Self::check_ints_for_f32`] for the input named `input` (a model's
    /// input name, so a multi-input model's refusal says which).
    fn check_input_ints_for_f32(self, input: &str, values: &[i64]) -> Result<()> {
        if self.allow_inexact {
            return Ok(());
        }
        match values
            .iter()
            .position(|v| v.unsigned_abs() > F32_EXACT_INT as u64)
        {
            Some(i) => Err(legible_core::Error::StateValue {
                input: input.into(),
                index: i,
                value: values[i].to_string(),
                reason: "an integer beyond 2^24 in magnitude, which float32 cannot hold exactly \
                         (allow it with --allow-inexact, `allow_inexact = true` in the set's [checks], \
                         or allow_inexact=True in Python)",
            }
            .into()),
            None => Ok(()),
        }
    }
}

fn non_finite(index: usize, value: f64) -> Error {
    legible_core::Error::StateValue {
        input: "states".into(),
        index,
        value: value.to_string(),
        reason: "not a finite number, and a policy does not act on it \
                 (allow it with --allow-non-finite, `allow_non_finite = true` in the set's [checks], \
                 or allow_non_finite=True in Python)",
    }
    .into()
}

impl StateCheck {
    /// `values` (input `input` of a network or model, outside a policy set)
    /// converted to `want` with [`arrays::coerce`], refusing integers an f32
    /// input cannot hold exactly unless [`Self::allow_inexact`]: the rule
    /// [`crate::PolicySet::states_from`] applies, so `legible qvalues` on a bare
    /// network does not silently round what `act` refuses. Non-finite floats
    /// pass: a bare network's Q-values of them are the caller's to inspect.
    pub fn coerce_input(self, input: &str, values: Tensor, want: DType) -> Result<Tensor> {
        if want == DType::F32 && !values.dtype().is_float() {
            let v = values
                .flatten_all()
                .and_then(|t| t.to_dtype(DType::I64))
                .and_then(|t| t.to_vec1::<i64>())
                .map_err(|e| Error::tensor(input, e))?;
            self.check_input_ints_for_f32(input, &v)?;
        }
        Ok(arrays::coerce(input, values, want)?)
    }

    /// [`Self::check_f32`] on a batch of f32 states about to run (other
    /// dtypes pass: integer states are what the set takes).
    pub(crate) fn check_tensor(self, states: &Tensor) -> Result<()> {
        if states.dtype() != DType::F32 || self.allow_non_finite {
            return Ok(());
        }
        let v = host::to_f32_vec(states).map_err(|e| Error::tensor("states", e))?;
        self.check_f32(&v)
    }
}
