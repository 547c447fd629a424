//! The engine's thread policy: splitting a batch's rows across threads
//! (`engine::threads::map_parts` on the spinning helper pool) gives the
//! same Q-values as one thread, for every form that splits (stacked MLPs,
//! a shared network over views, a chunked ONNX plan and a safetensors
//! convolutional network, a single ONNX model's `forward_rows`), and so
//! does splitting the work of a batch too small to split by rows (1, 3 and
//! 8 rows: a conv's images, a wide layer's weight rows into partial sums).
//!
//! One test function, because the thread cap is process-wide: it runs
//! every case at one thread, raises the cap to two, and runs them again.
//! Tolerance: 1e-6 absolute; each row is computed by the same kernels
//! either way, so the results are identical except where a wide layer's
//! sum is split in two (the Nature CNN's 3136 x 512: rounding, ~1e-7).

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use legible_policy::{PolicySet, Query};
use legible_testing::{max_abs_diff, npy};

fn models() -> PathBuf {
    legible_testing::models()
}

/// `states` repeated along the batch axis to `rows` rows.
fn batch_of(states: &Tensor, rows: usize) -> Tensor {
    let n = states.dims()[0];
    let reps = rows.div_ceil(n);
    let all = Tensor::cat(&vec![states.clone(); reps], 0).unwrap();
    all.narrow(0, 0, rows).unwrap()
}

#[test]
fn two_threads_give_the_same_q_values_as_one() {
    let cases: Vec<(PolicySet, Tensor)> = [
        ("cartpole-targets/set.toml", 250),
        ("tunnel/set.toml", 37),
        ("tunnel/set-onnx.toml", 37),
    ]
    .into_iter()
    .map(|(file, rows)| {
        let dir = models().join(file);
        let set = PolicySet::load(&dir, &Device::Cpu).unwrap();
        let states = npy(&dir.parent().unwrap().join("states.npy"));
        (set, batch_of(&states, rows))
    })
    .collect();
    let fixtures = legible_testing::fixtures();
    let single: Vec<(legible_onnx::OnnxModel, Tensor)> = ["tunnel_embed", "cartpole_mlp"]
        .into_iter()
        .map(|name| {
            let dir = fixtures.join("onnx").join(name);
            let model = legible_onnx::OnnxModel::load(&dir.join("legacy.onnx"), &Device::Cpu).unwrap();
            (model, batch_of(&npy(&dir.join("input_b5.npy")), 150))
        })
        .collect();
    let run = |set: &PolicySet, states: &Tensor| {
        (
            set.q_values(states).unwrap(),
            set.q_values_with(
                states,
                Query {
                    one_policy_at_a_time: true,
                    ..Query::default()
                },
            )
            .unwrap(),
        )
    };
    // Batches too small to split by rows: the conv kernels split one
    // image's output rows (or patch blocks) across threads instead.
    let small: Vec<(legible_onnx::OnnxModel, Tensor)> = ["nature_cnn", "tunnel_embed"]
        .into_iter()
        .flat_map(|name| {
            let dir = fixtures.join("onnx").join(name);
            let input = npy(&dir.join("input_b5.npy"));
            [1, 3, 8].map(|rows| {
                let model = legible_onnx::OnnxModel::load(&dir.join("legacy.onnx"), &Device::Cpu).unwrap();
                (model, batch_of(&input, rows))
            })
        })
        .collect();
    // At every SIMD level this CPU runs (each level's kernels split the
    // same way).
    legible_core::engine::simd::for_each_level(|level| {
        eprintln!("SIMD level {level}");
        legible_core::engine::threads::set_max_threads(1);
        let one: Vec<_> = cases.iter().map(|(s, x)| run(s, x)).collect();
        let whole: Vec<Tensor> = single
            .iter()
            .map(|(m, x)| m.run(std::slice::from_ref(x)).unwrap().remove(0))
            .collect();
        let small_one: Vec<Tensor> = small.iter().map(|(m, x)| m.forward_rows(x).unwrap()).collect();
        legible_core::engine::threads::set_max_threads(2);
        for ((model, x), want) in single.iter().zip(&whole) {
            let got = model.forward_rows(x).unwrap();
            assert!(max_abs_diff(&got, want) <= 1e-6, "forward_rows over threads");
        }
        for ((model, x), want) in small.iter().zip(&small_one) {
            for _ in 0..20 {
                let got = model.forward_rows(x).unwrap();
                let d = max_abs_diff(&got, want);
                assert!(
                    d <= 1e-6,
                    "{}, batch {}: one image over threads, diff {d}",
                    model.info.path.display(),
                    x.dims()[0]
                );
            }
        }
        for ((set, states), (batched1, seq1)) in cases.iter().zip(&one) {
            let (batched2, seq2) = run(set, states);
            assert!(
                max_abs_diff(batched1, &batched2) <= 1e-6,
                "{}: batched",
                set.name()
            );
            assert!(max_abs_diff(seq1, &seq2) <= 1e-6, "{}: one at a time", set.name());
            assert!(
                max_abs_diff(&batched2, &seq2) <= 1e-4,
                "{}: batched vs one at a time",
                set.name()
            );
            // Many calls in a row: the helper hand-over never loses a part.
            for _ in 0..50 {
                let again = set.q_values(states).unwrap();
                assert!(max_abs_diff(&again, &batched2) == 0.0, "{}: repeat", set.name());
            }
        }
        legible_core::engine::threads::set_max_threads(1);
    });
}
