//! The legibility head alone (fused host kernel and candle-ops path) at the
//! sizes a CartPole-scale server sees, next to the Q-network forward it is
//! added to.
//!
//! cargo bench --bench legibility_head -- --quick

use std::hint::black_box;
use std::path::Path;

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use legible::head::{LegibilityHead, LegibilityInputs, ObserverModel};

/// Deterministic Q-values in [-5, 5).
fn q_values(n: usize, seed: u64) -> Vec<f32> {
    let mut x = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((x >> 40) as f32 / (1u64 << 24) as f32) * 10.0 - 5.0
        })
        .collect()
}

fn bench_head(cr: &mut Criterion) {
    let sizes = [(1, 4, 2), (64, 4, 2), (256, 4, 2), (256, 16, 2)];
    let observers = [
        ("boltzmann", ObserverModel::Boltzmann { tau: 1.0 }),
        ("greedy", ObserverModel::Greedy),
    ];
    for (name, model) in observers {
        let head = LegibilityHead::new(model, 1.0).unwrap();
        let mut group = cr.benchmark_group(format!("legibility_head/{name}"));
        for (b, c, a) in sizes {
            let q = Tensor::from_vec(q_values(b * c * a, 7), (b, c, a), &Device::Cpu).unwrap();
            let pursued: Vec<usize> = (0..b).map(|i| i % c).collect();
            let id = format!("B{b}_C{c}_A{a}");
            group.bench_with_input(BenchmarkId::new("fused", &id), &q, |bn, q| {
                bn.iter(|| {
                    head.compute(&LegibilityInputs::new(black_box(q), &pursued))
                        .unwrap()
                })
            });
            group.bench_with_input(BenchmarkId::new("candle_ops", &id), &q, |bn, q| {
                bn.iter(|| {
                    head.compute_ops(&LegibilityInputs::new(black_box(q), &pursued))
                        .unwrap()
                })
            });
        }
        group.finish();
    }
}

/// The CartPole Q-network (4-120-84-2 MLP) forward at B = 256, for scale.
fn bench_forward(cr: &mut Criterion) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/cartpole/cartpole.onnx");
    let Ok(model) = legible::onnx::OnnxModel::load(&path, &Device::Cpu) else {
        eprintln!("skipping the forward benchmark: cannot load {}", path.display());
        return;
    };
    let obs = Tensor::from_vec(q_values(256 * 4, 3), (256, 4), &Device::Cpu).unwrap();
    cr.bench_function("cartpole_forward/B256", |bn| {
        bn.iter(|| model.run(std::slice::from_ref(black_box(&obs))).unwrap())
    });
}

criterion_group!(benches, bench_head, bench_forward);
criterion_main!(benches);
