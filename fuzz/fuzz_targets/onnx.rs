//! The ONNX loader and plan builder: protobuf decode, graph checks,
//! initializers, constant folding, fusion, stages, then one run at batch 2
//! when the plan has one f32 input of known row shape.
#![no_main]

mod common;

use candle_core::{Device, Tensor};
use candle_onnx::onnx::ModelProto;
use legible_onnx::model::Graph;
use legible_onnx::plan::Plan;
use libfuzzer_sys::fuzz_target;
use prost::Message;

fuzz_target!(|data: &[u8]| {
    common::init();
    let Ok(model) = ModelProto::decode(data) else { return };
    let dir = std::env::temp_dir();
    let Ok(graph) = Graph::from_proto(model, "fuzz.onnx".as_ref(), &dir, &Device::Cpu) else {
        return;
    };
    let Ok(plan) = Plan::build(&graph, &Device::Cpu) else { return };
    let [input] = plan.inputs.as_slice() else { return };
    let dims: Option<Vec<usize>> = input
        .shape
        .iter()
        .map(|d| d.eval(2).and_then(|v| usize::try_from(v).ok()))
        .collect();
    let Some(dims) = dims else { return };
    if dims.iter().product::<usize>() > 1 << 16 || input.dtype != candle_core::DType::F32 {
        return;
    }
    if let Ok(x) = Tensor::zeros(dims, input.dtype, &Device::Cpu) {
        let _ = plan.run(&[x]);
    }
});
