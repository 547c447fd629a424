//! A forward pass cut into stages with chunk sizes of their own
//! (`Plan::stages`): the Nature CNN's convolutions run over cache-sized
//! chunks of 16 images and its 3136 x 512 layer over the whole batch, while
//! an MLP whose weights stay in cache is one stage. The staged pass gives
//! the Q-values of one plan call over the whole batch (1e-5 absolute: the
//! same kernels per row, only the chunking differs), and the profile counts
//! each step once per chunk of its own stage.

use candle_core::{Device, Tensor};
use legible_core::engine::chunks::chunk_rows;
use legible_onnx::OnnxModel;

use legible_testing::max_abs_diff;

fn load(name: &str) -> OnnxModel {
    let path = legible_testing::fixtures()
        .join("onnx")
        .join(name)
        .join("legacy.onnx");
    OnnxModel::load(&path, &Device::Cpu).unwrap()
}

fn step_of(model: &OnnxModel, node: &str) -> usize {
    let times = model.plan.step_times();
    times
        .iter()
        .position(|t| t.node == node)
        .unwrap_or_else(|| panic!("no step for {node}"))
}

#[test]
fn the_nature_cnn_runs_its_dense_layer_over_the_whole_batch() {
    let model = load("nature_cnn");
    let device = Device::Cpu;
    let stages = model
        .plan
        .stages(256, |b| chunk_rows(b, &device))
        .expect("one input, one output");
    assert_eq!(stages.len(), 2, "{stages:?}");
    let fc = step_of(&model, "/fc/Gemm");
    let conv3 = step_of(&model, "/conv3/Conv");
    assert!(
        stages[0].steps().contains(&conv3) && stages[0].chunk() == 16,
        "{stages:?}"
    );
    assert!(
        stages[1].steps().contains(&fc) && stages[1].chunk() == 256,
        "{stages:?}"
    );
    assert!(stages[0].feeds(&stages[1]), "{stages:?}");
    // Few rows: the weights stream once per chunk whatever the cut, and
    // the stages' chunks never exceed the batch.
    for rows in [1, 16, 40] {
        let stages = model.plan.stages(rows, |b| chunk_rows(b, &device)).unwrap();
        assert!(stages.iter().all(|s| s.chunk() <= rows), "{rows}: {stages:?}");
        assert!(stages.windows(2).all(|w| w[0].feeds(&w[1])), "{rows}: {stages:?}");
        assert_eq!(stages[0].steps().start, 0);
        assert_eq!(stages.last().unwrap().steps().end, model.plan.step_times().len());
    }
}

#[test]
fn an_mlp_in_cache_is_one_stage() {
    let model = load("cartpole_mlp");
    let device = Device::Cpu;
    for rows in [1, 256, 5000] {
        let stages = model.plan.stages(rows, |b| chunk_rows(b, &device)).unwrap();
        assert_eq!(stages.len(), 1, "{rows}: {stages:?}");
        assert_eq!(stages[0].steps(), 0..model.plan.step_times().len());
    }
}

#[test]
fn staged_pass_matches_one_call_and_profiles_per_chunk() {
    let model = load("nature_cnn");
    let rows = 40;
    let x = Tensor::rand(0f32, 255f32, (rows, 4, 84, 84), &Device::Cpu).unwrap();
    let whole = model.run(std::slice::from_ref(&x)).unwrap().swap_remove(0);
    let staged = model.forward_rows(&x).unwrap();
    assert_eq!(staged.dims(), whole.dims());
    let diff = max_abs_diff(&staged, &whole);
    assert!(diff < 1e-5, "staged vs one call: {diff}");

    let mut times = model.plan.step_times();
    let profiled = model.forward_rows_profiled(&x, &mut times).unwrap();
    assert!(max_abs_diff(&profiled, &whole) < 1e-5);
    // 40 rows: the convs in chunks of 14 (three), the dense layer once.
    let (conv1, fc) = (step_of(&model, "/conv1/Conv"), step_of(&model, "/fc/Gemm"));
    assert_eq!(times[conv1].calls, 3, "{times:?}");
    assert_eq!(times[fc].calls, 1, "{times:?}");
}

/// The plan's multiply-adds per row (what decides a batch split across
/// threads): every Gemm's K x M and every Conv's Cg x kh x kw per output
/// value; unknown where a kernel's work is not counted (the tunnel net's
/// embedding convs).
#[test]
fn the_plan_counts_multiply_adds_per_row() {
    let cartpole = load("cartpole_mlp");
    let all = |m: &OnnxModel| m.plan.macs_per_row(0..m.plan.step_count());
    assert_eq!(all(&cartpole), Some(4 * 120 + 120 * 84 + 84 * 2));
    // The Nature CNN: 9.35 M multiply-adds, the 18.7 MFLOP per image of
    // its three convs and two Linears.
    let cnn = load("nature_cnn");
    let convs = 400 * 32 * (4 * 8 * 8) + 81 * 64 * (32 * 4 * 4) + 49 * 64 * (64 * 3 * 3);
    assert_eq!(all(&cnn), Some(convs + 3136 * 512 + 512 * 6));
    let fc = step_of(&cnn, "/fc/Gemm");
    assert_eq!(cnn.plan.macs_per_row(fc..fc + 1), Some(3136 * 512));
    assert_eq!(all(&load("tunnel_embed")), None);
}
