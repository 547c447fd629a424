//! Parity with PyTorch on real exports: every fixture network, exported by
//! both of PyTorch's exporters (legacy TorchScript at opset 17, dynamo at
//! opset 20 with external data), at batch 1 and batch 5, through one plan.
//!
//! Tolerance: 1e-5 absolute. onnxruntime matches these references to about
//! 1e-7; the networks are untrained, so outputs are small (|q| ~ 0.03 to
//! 0.1) and a looser bound would hide real errors.

use candle_core::Device;
use legible_core::engine::simd::for_each_level;
use legible_onnx::OnnxModel;
use legible_testing::{fixtures, manifest, max_abs_diff, npy};

const TOL: f64 = 1e-5;

fn check(net: &str, export: &str) {
    let dir = fixtures().join("onnx").join(net);
    let model = OnnxModel::load(&dir.join(format!("{export}.onnx")), &Device::Cpu)
        .unwrap_or_else(|e| panic!("{net}/{export}: {e}"));
    // Every kernel build this CPU runs (avx512, avx2, portable on an
    // AVX-512 machine), one plan.
    for_each_level(|level| {
        for b in [1, 5] {
            let x = npy(&dir.join(format!("input_b{b}.npy")));
            let want = npy(&dir.join(format!("expected_b{b}.npy")));
            let got = model
                .run(&[x])
                .unwrap_or_else(|e| panic!("{net}/{export} b{b} {level}: {e}"));
            assert_eq!(got.len(), 1);
            let d = max_abs_diff(&got[0], &want);
            assert!(
                d <= TOL,
                "{net}/{export} batch {b} at {level}: max |diff| {d:e} > {TOL:e}"
            );
        }
    });
}

/// A NaN, +inf or -inf in one state makes that state's Q-values all NaN,
/// as onnxruntime's are for these fixtures (checked with onnxruntime 1.32:
/// every fused ReLU keeps NaN), and leaves the other states alone, at every
/// SIMD level.
#[test]
fn non_finite_states_give_nan_q_values_like_onnxruntime() {
    for net in ["cartpole_mlp", "sb3_dqn", "dueling", "multihead", "nature_cnn"] {
        let dir = fixtures().join("onnx").join(net);
        let model = OnnxModel::load(&dir.join("legacy.onnx"), &Device::Cpu).unwrap();
        let x = npy(&dir.join("input_b5.npy"));
        let dims = x.dims().to_vec();
        let clean = model.run(std::slice::from_ref(&x)).unwrap().remove(0);
        let clean: Vec<f32> = clean.flatten_all().unwrap().to_vec1().unwrap();
        let per_row = clean.len() / dims[0];
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut v: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
            let row1 = v.len() / dims[0];
            v[row1] = bad; // row 1's first value
            let xb = candle_core::Tensor::from_vec(v, dims.as_slice(), &Device::Cpu).unwrap();
            for_each_level(|level| {
                let q = model.run(std::slice::from_ref(&xb)).unwrap().remove(0);
                let q: Vec<f32> = q.flatten_all().unwrap().to_vec1().unwrap();
                for (i, (&got, &want)) in q.iter().zip(&clean).enumerate() {
                    if i / per_row == 1 {
                        assert!(
                            got.is_nan(),
                            "{net} {level} state {bad}: Q[{i}] = {got}, want NaN"
                        );
                    } else {
                        assert!(
                            (got - want).abs() <= 1e-6,
                            "{net} {level}: Q[{i}] {got} vs {want}"
                        );
                    }
                }
            });
        }
    }
}

macro_rules! parity {
    ($($name:ident),*) => {$(
        mod $name {
            #[test]
            fn legacy() { super::check(stringify!($name), "legacy") }
            #[test]
            fn dynamo() { super::check(stringify!($name), "dynamo") }
        }
    )*};
}

parity!(
    cartpole_mlp,
    sb3_dqn,
    nature_cnn,
    dueling,
    tunnel_embed,
    multihead
);

#[test]
fn manifest_lists_every_tested_network() {
    let names: Vec<String> = manifest()
        .iter()
        .map(|m| m["name"].as_str().unwrap().to_string())
        .collect();
    for n in [
        "cartpole_mlp",
        "sb3_dqn",
        "nature_cnn",
        "dueling",
        "tunnel_embed",
        "multihead",
    ] {
        assert!(names.iter().any(|m| m == n), "{n} missing from manifest");
    }
}

#[test]
fn one_plan_serves_many_batch_sizes() {
    let dir = fixtures().join("onnx/cartpole_mlp");
    let model = OnnxModel::load(&dir.join("legacy.onnx"), &Device::Cpu).unwrap();
    let x5 = npy(&dir.join("input_b5.npy"));
    let want5 = npy(&dir.join("expected_b5.npy"));
    // Rows are independent: running them one by one through the same plan
    // gives the batched result.
    for r in 0..5 {
        let row = x5.narrow(0, r, 1).unwrap();
        let got = model.run(&[row]).unwrap();
        assert!(max_abs_diff(&got[0], &want5.narrow(0, r, 1).unwrap()) <= TOL);
    }
    // A large batch of repeated rows.
    let big = x5.repeat((60, 1)).unwrap();
    let got = model.run(&[big]).unwrap();
    assert_eq!(got[0].dims(), &[300, 2]);
    assert!(max_abs_diff(&got[0].narrow(0, 295, 5).unwrap(), &want5) <= TOL);
}

/// The trained policy shipped in models/ (the README's main command)
/// reproduces the Q-values PyTorch computed for its 64 real states.
#[test]
fn shipped_cartpole_policy_matches_pytorch() {
    let dir = legible_testing::models().join("cartpole");
    let model = OnnxModel::load(&dir.join("cartpole.onnx"), &Device::Cpu).unwrap();
    let got = model.run(&[npy(&dir.join("states.npy"))]).unwrap();
    let want = npy(&dir.join("qvalues.npy"));
    let d = max_abs_diff(&got[0], &want);
    // These Q-values reach 103, where one f32 ulp is 7.6e-6: the issue's
    // 1e-4 absolute bound, not the 1e-5 the small fixtures meet, applies.
    assert!(d <= 1e-4, "max |diff| {d:e}");
}

/// Convs that feed only convs hand their output on channels-last, and so
/// does the tunnel net's Transpose from NHWC (the parity checks above run
/// these plans); a conv read by anything else (Flatten, Reshape) stays NCHW.
/// Every SIMD level has the packed dense kernel, so on every CPU.
#[test]
fn conv_chains_run_channels_last() {
    let labels = |net: &str| {
        let path = fixtures().join("onnx").join(net).join("legacy.onnx");
        OnnxModel::load(&path, &Device::Cpu).unwrap().plan.step_labels()
    };
    let nature = labels("nature_cnn");
    let convs: Vec<&String> = nature.iter().filter(|l| l.contains("Conv")).collect();
    assert_eq!(convs.len(), 3, "{nature:?}");
    assert!(
        convs[0].ends_with("[nhwc]") && convs[1].ends_with("[nhwc]"),
        "{nature:?}"
    );
    assert!(!convs[2].ends_with("[nhwc]"), "{nature:?}");
    let tunnel = labels("tunnel_embed");
    let count = |what: &str| {
        tunnel
            .iter()
            .filter(|l| l.starts_with(what) && l.ends_with("[nhwc]"))
            .count()
    };
    // The embedding lookups, their adds and transposes are folded into the
    // first convs (`ops::conv::embedding`), which hand NHWC to the next.
    assert_eq!(count("Embedding*Conv"), 3, "{tunnel:?}");
    assert!(!tunnel.iter().any(|l| l.starts_with("Transpose")), "{tunnel:?}");
}
