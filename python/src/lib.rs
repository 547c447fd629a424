//! legible-python: the `legible` Python package's extension module
//! (`legible._legible`), a thin PyO3 layer over the engine crates.
//!
//! What it is: `#[pyclass]` wrappers over `legible-policy`'s `PolicySet`
//! (Q-values, legible actions), `legible-head`'s sequential observer
//! (`Episode`), an SB3-style `Agent`, and `legible-onnx`'s `OnnxModel`
//! (`Model`). numpy arrays are borrowed, never cast; every engine call
//! releases the GIL and catches panics, so no panic reaches the interpreter.
//!
//! What it may use: the engine crates (core, onnx, nets, head, policy),
//! pyo3 and numpy. Not the server, the experiments or the CLI.

mod act;
mod agent;
mod arrays;
mod episode;
mod errors;
mod model;
mod policy_set;
mod set;

use pyo3::prelude::*;

/// The engine's thread policy, set up once per process (the CLI's default:
/// kernels on the calling thread, `LEGIBLE_THREADS` honoured).
pub(crate) fn init_threads() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(legible_core::engine::threads::init);
}

/// Actions drawn from `softmax(Q_leg / tau)`, seeded when asked.
pub(crate) fn sample(
    out: &legible_head::LegibilityOutput,
    tau: f64,
    seed: Option<u64>,
) -> legible_core::Result<Vec<u32>> {
    use rand::SeedableRng;
    let mut rng = match seed {
        Some(s) => rand::rngs::StdRng::seed_from_u64(s),
        None => rand::rngs::StdRng::from_os_rng(),
    };
    out.sample_actions(tau, &mut rng)
}

/// Sets how many threads the engine may use for one call (1: the calling
/// thread only, the default). Work too small to split stays on the caller.
#[pyfunction]
fn set_threads(n: usize) -> PyResult<()> {
    if n == 0 {
        return Err(errors::LegibleValueError::new_err(
            "set_threads: n must be at least 1",
        ));
    }
    init_threads();
    legible_core::engine::threads::set_max_threads(n);
    Ok(())
}

/// How many threads the engine may use for one call.
#[pyfunction]
fn get_threads() -> usize {
    init_threads();
    legible_core::engine::threads::max_threads()
}

#[pymodule]
fn _legible(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // The SIMD level settled at import, as the CLI does at start-up: a bad
    // `LEGIBLE_SIMD` (unknown, or a level this CPU lacks) is a
    // `LegibleValueError` from `import legible` naming the variable, not a
    // silent fall-back to the detected level at the first call.
    legible_core::engine::simd::init().map_err(errors::to_py)?;
    m.add_class::<set::PyPolicySet>()?;
    m.add_class::<act::ActResult>()?;
    m.add_class::<episode::Episode>()?;
    m.add_class::<agent::Agent>()?;
    m.add_class::<model::Model>()?;
    m.add_function(wrap_pyfunction!(set_threads, m)?)?;
    m.add_function(wrap_pyfunction!(get_threads, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
