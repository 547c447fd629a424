//! Forward pass of each fixture network (legacy export) at batch 1 and 256,
//! and of the recurrent Q-networks (GRU, 2-layer LSTM) at batch 1 and 64.
//!
//! Guards against regressions in the plan's kernels: the Linear GEMV/gemm
//! path (CartPole, SB3, dueling, multi-head), Conv's host paths (Nature
//! CNN), Gather embedding lookups (tunnel net), the GRU/LSTM host
//! recurrence, and the per-call overhead of running a plan (batch 1).

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use legible::onnx::OnnxModel;

fn fixture(net: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/onnx");
    match net.strip_prefix("recurrent/") {
        Some(name) => dir.join("recurrent").join(format!("{name}.onnx")),
        None => dir.join(net).join("legacy.onnx"),
    }
}

fn input(model: &OnnxModel, batch: usize) -> Tensor {
    let spec = &model.plan.inputs[0];
    let dims: Vec<usize> = spec
        .shape
        .iter()
        .map(|d| d.eval(batch).expect("known dims") as usize)
        .collect();
    let x = Tensor::rand(0f32, 1f32, dims, &Device::Cpu).expect("rand");
    match spec.dtype {
        DType::F32 => x,
        dt => x.ge(0.5).and_then(|t| t.to_dtype(dt)).expect("cast"),
    }
}

fn forward(c: &mut Criterion) {
    legible::engine::threads::set_max_threads(1);
    let mut group = c.benchmark_group("forward");
    for net in [
        "cartpole_mlp",
        "sb3_dqn",
        "dueling",
        "multihead",
        "tunnel_embed",
        "nature_cnn",
    ] {
        let model = OnnxModel::load(&fixture(net), &Device::Cpu).expect("fixture loads");
        for batch in [1usize, 256] {
            if net == "nature_cnn" && batch == 256 {
                group.sample_size(10);
            }
            let x = input(&model, batch);
            group.throughput(Throughput::Elements(batch as u64));
            group.bench_with_input(BenchmarkId::new(net, batch), &x, |b, x| {
                b.iter(|| model.run(std::slice::from_ref(x)).expect("runs"))
            });
        }
    }
    for net in ["recurrent/drqn_gru", "recurrent/lstm_2_layers"] {
        let model = OnnxModel::load(&fixture(net), &Device::Cpu).expect("fixture loads");
        for batch in [1usize, 64] {
            let x = input(&model, batch);
            group.throughput(Throughput::Elements(batch as u64));
            group.bench_with_input(BenchmarkId::new(net, batch), &x, |b, x| {
                b.iter(|| model.run(std::slice::from_ref(x)).expect("runs"))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, forward);
criterion_main!(benches);
