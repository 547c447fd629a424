//! Q-values of a policy set of C same-architecture CartPole MLPs (the four
//! trained policies of `models/cartpole-targets/`, cycled to fill C = 1, 4
//! and 16), batched into one pass against the same policies run one after
//! another, at batch 1, 64 and 256.
//!
//! Guards against regressions in the Stacked form (`policy::stacked`: the
//! shared first layer, the strided per-policy blocks, `engine::dense`'s
//! packed kernel) and in the per-call overhead of a set.

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use legible::policy::{PolicySet, PolicySetConfig};

const NETS: [&str; 4] = ["far-left", "left", "right", "far-right"];

fn set_of(c: usize) -> PolicySet {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/cartpole-targets");
    let text: String = (0..c)
        .map(|i| {
            format!(
                "[[policy]]\nname = \"p{i}\"\nmodel = \"{}.onnx\"\n",
                NETS[i % NETS.len()]
            )
        })
        .collect();
    let path = dir.join(format!("bench-{c}.toml"));
    let cfg = PolicySetConfig::parse(&text, &path).expect("set parses");
    PolicySet::from_config(cfg, &path, &Device::Cpu).expect("set loads")
}

fn policy_set(crit: &mut Criterion) {
    legible::engine::threads::set_max_threads(1);
    let mut group = crit.benchmark_group("policy_set");
    for c in [1usize, 4, 16] {
        let set = set_of(c);
        for batch in [1usize, 64, 256] {
            let x = Tensor::rand(-1f32, 1f32, (batch, 4), &Device::Cpu).expect("rand");
            group.throughput(Throughput::Elements((batch * c) as u64));
            group.bench_with_input(BenchmarkId::new(format!("batched/C={c}"), batch), &x, |b, x| {
                b.iter(|| set.q_values(x).expect("runs"))
            });
            group.bench_with_input(
                BenchmarkId::new(format!("sequential/C={c}"), batch),
                &x,
                |b, x| {
                    b.iter(|| {
                        set.q_values_with(
                            x,
                            legible::policy::Query {
                                one_policy_at_a_time: true,
                                ..Default::default()
                            },
                        )
                        .expect("runs")
                    })
                },
            );
        }
    }
    group.finish();
}

criterion_group!(benches, policy_set);
criterion_main!(benches);
