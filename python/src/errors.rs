//! The library's typed error as Python exceptions (`legible._errors`):
//! the message is the CLI's (`{:#}`: the error and its causes), the class
//! a `LegibleError` that is also the built-in a user would catch.

use legible_core::{ErrorKind, HasKind};
use pyo3::prelude::*;

pyo3::import_exception!(legible._errors, LegibleError);
pyo3::import_exception!(legible._errors, LegibleFileNotFoundError);
pyo3::import_exception!(legible._errors, LegibleOSError);
pyo3::import_exception!(legible._errors, LegibleValueError);
pyo3::import_exception!(legible._errors, LegibleTypeError);

/// `err`, any layer crate's error, as the Python exception of its kind
/// ([`ErrorKind`]): the one place the kinds become exception classes.
pub fn to_py<E: HasKind + std::error::Error + 'static>(err: E) -> PyErr {
    let msg = legible_core::error::chain(&err);
    match err.kind() {
        ErrorKind::NotFound => LegibleFileNotFoundError::new_err(msg),
        ErrorKind::Io => LegibleOSError::new_err(msg),
        ErrorKind::Engine => LegibleError::new_err(msg),
        ErrorKind::Model | ErrorKind::Request => LegibleValueError::new_err(msg),
    }
}

/// A failed engine call as a `LegibleError`, for a panic caught before it
/// reaches the interpreter.
pub fn internal(what: &str) -> PyErr {
    LegibleError::new_err(format!(
        "internal error in {what} (a bug in legible: please report it with the model and input)"
    ))
}

/// Runs the engine call `f` with the GIL released (other Python threads run
/// meanwhile), a panic turned into a `LegibleError` instead of unwinding
/// into the interpreter.
pub fn engine<T, E, F>(py: Python<'_>, what: &str, f: F) -> PyResult<T>
where
    T: Send,
    E: HasKind + std::error::Error + Send + 'static,
    F: FnOnce() -> Result<T, E> + Send,
{
    match py.detach(|| std::panic::catch_unwind(std::panic::AssertUnwindSafe(f))) {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(to_py(e)),
        Err(_) => Err(internal(what)),
    }
}
