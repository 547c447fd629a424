//! Load-to-first-inference: read, check and plan a model, then run it once.
//!
//! Guards the load path: initializers converted once, external data read
//! once per file, shape sub-graph folding, fusion. A regression here is what
//! a server restart or a CLI call pays.

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, Criterion};
use legible::onnx::OnnxModel;

fn load_and_run(c: &mut Criterion) {
    legible::engine::threads::set_max_threads(1);
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/onnx");
    let mut group = c.benchmark_group("load_to_first_inference");
    group.sample_size(20);
    for (net, export) in [
        ("cartpole_mlp", "legacy"),
        ("nature_cnn", "legacy"),
        ("nature_cnn", "dynamo"),
    ] {
        let path = dir.join(net).join(format!("{export}.onnx"));
        let x = Tensor::read_npy(dir.join(net).join("input_b1.npy")).expect("fixture input");
        group.bench_function(format!("{net}/{export}"), |b| {
            b.iter(|| {
                let model = OnnxModel::load(&path, &Device::Cpu).expect("loads");
                model.run(std::slice::from_ref(&x)).expect("runs")
            })
        });
    }
    group.finish();
}

criterion_group!(benches, load_and_run);
criterion_main!(benches);
