//! `legible.Model`: a plain ONNX forward pass, as an inference runtime.

use std::path::PathBuf;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use legible_onnx::OnnxModel;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::{self, Borrowed};
use crate::errors::{engine, LegibleTypeError, LegibleValueError};

/// An ONNX model compiled once (constants folded, layers fused) and run on
/// numpy arrays: ``Model.load(path).run(x)``.
///
/// ``run`` takes one array (a one-input model) or a dict of arrays by input
/// name, each of the input's dtype (float32 or int64; never cast), and
/// returns one array (a one-output model) or a dict by output name. Any batch
/// size runs on the same plan. The GIL is released while it runs.
#[pyclass(module = "legible", name = "Model", frozen)]
pub struct Model {
    model: Arc<OnnxModel>,
}

fn spec_dict<'py>(
    py: Python<'py>,
    name: &str,
    dtype: candle_core::DType,
    shape: String,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("name", name)?;
    d.set_item("dtype", arrays::dtype_name(dtype))?;
    d.set_item("shape", shape)?;
    Ok(d)
}

#[pymethods]
impl Model {
    /// Read, check and compile an ONNX file (external data beside it).
    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<Model> {
        let model = engine(py, "Model.load", || {
            crate::init_threads();
            OnnxModel::load(&path, &Device::Cpu)
        })?;
        Ok(Model {
            model: Arc::new(model),
        })
    }

    /// The inputs: ``[{"name", "dtype", "shape"}]`` (``N`` is the batch).
    #[getter]
    fn inputs<'py>(&self, py: Python<'py>) -> PyResult<Vec<Bound<'py, PyDict>>> {
        self.model
            .info
            .inputs
            .iter()
            .map(|i| spec_dict(py, &i.name, i.dtype, i.shape_string()))
            .collect()
    }

    /// The outputs: ``[{"name", "dtype", "shape"}]``, as the planner inferred them.
    #[getter]
    fn outputs<'py>(&self, py: Python<'py>) -> PyResult<Vec<Bound<'py, PyDict>>> {
        self.model
            .plan
            .outputs
            .iter()
            .map(|o| {
                let shape = o
                    .fact
                    .shape
                    .as_deref()
                    .map(legible_onnx::fact::shape_string)
                    .unwrap_or_else(|| "[?]".into());
                spec_dict(py, &o.name, o.fact.dtype, shape)
            })
            .collect()
    }

    /// The forward pass: one array, or a dict of arrays by input name.
    fn run<'py>(&self, py: Python<'py>, x: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let specs = &self.model.plan.inputs;
        let mut borrowed: Vec<Borrowed<'py>> = Vec::with_capacity(specs.len());
        if let Ok(d) = x.cast::<PyDict>() {
            for spec in specs {
                let v = d.get_item(&spec.name)?.ok_or_else(|| {
                    LegibleValueError::new_err(format!("run: no array for input '{}'", spec.name))
                })?;
                borrowed.push(arrays::borrow(&v, spec.dtype, &spec.name)?);
            }
            if d.len() != specs.len() {
                let names: Vec<&str> = specs.iter().map(|s| s.name.as_str()).collect();
                return Err(LegibleValueError::new_err(format!(
                    "run: {} arrays given; the model's inputs are {names:?}",
                    d.len()
                )));
            }
        } else if specs.len() == 1 {
            borrowed.push(arrays::borrow(x, specs[0].dtype, &specs[0].name)?);
        } else {
            return Err(LegibleTypeError::new_err(format!(
                "run: the model has {} inputs: pass a dict of arrays by name",
                specs.len()
            )));
        }
        let inputs: Vec<Tensor> = borrowed.iter().map(arrays::to_tensor).collect::<PyResult<_>>()?;
        let outs = engine(py, "Model.run", || self.model.run_batched(&inputs))?;
        if outs.len() == 1 {
            return arrays::tensor_array(py, &outs[0]);
        }
        let d = PyDict::new(py);
        for (spec, t) in self.model.plan.outputs.iter().zip(&outs) {
            d.set_item(&spec.name, arrays::tensor_array(py, t)?)?;
        }
        Ok(d.into_any())
    }

    fn __repr__(&self) -> String {
        format!("Model({:?})", self.model.info.path.display().to_string())
    }
}
