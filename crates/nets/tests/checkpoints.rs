//! SB3 and CleanRL checkpoints loaded as they are: each file of
//! `tests/fixtures/checkpoints/` (made by the real libraries,
//! `scripts/make_checkpoint_fixtures.py`) is loaded with its architecture
//! inferred, run on its `NAME.states.npy`, and compared with the Q-values
//! the library computed (`NAME.q.npy`); a spec override, and the errors.
//! Through a policy set: crates/policy/tests/checkpoints.rs; through the
//! CLI: tests/cli_checkpoints.rs.
//!
//! Tolerance: 1e-5 absolute (measured: at most 9e-8; the networks are
//! untrained, |q| < 1, and a wrong layer, scale or quantile fold is off by
//! 1e-2 or more).

use candle_core::{Device, Tensor};
use legible_nets::checkpoint::{load_network, ModelFile, Weights};
use legible_nets::models::ArchSpec;

const TOL: f64 = 1e-5;

use legible_testing::{
    checkpoint_states, checkpoint_stem as stem, checkpoints as dir, npy, CHECKPOINTS as FILES,
};

fn states(file: &str, dtype: candle_core::DType) -> Tensor {
    legible_core::arrays::coerce("states", checkpoint_states(file), dtype).unwrap()
}

#[test]
fn every_checkpoint_gives_the_q_values_its_library_computed() {
    for file in FILES {
        let path = dir().join(file);
        let net = load_network(&path, None, &Device::Cpu).unwrap_or_else(|e| panic!("{file}: {e:#}"));
        let q = net.forward(&states(file, net.input().dtype)).unwrap();
        let want = npy(&dir().join(format!("{}.q.npy", stem(file))));
        let d = legible_testing::max_abs_diff(&q, &want);
        assert!(d < TOL, "{file}: {d} off");
    }
}

#[test]
fn the_inferred_architectures_are_what_the_libraries_built() {
    let spec = |f: &str| {
        let path = dir().join(f);
        Weights::read(&path, ModelFile::of(&path).unwrap())
            .unwrap()
            .infer(&path)
            .unwrap()
            .spec
    };
    let ArchSpec::Mlp(m) = spec("sb3_dqn_deep_tanh.zip") else {
        panic!()
    };
    assert_eq!((m.input, m.hidden.clone(), m.actions), (6, vec![64, 64, 64], 3));
    assert_eq!(m.activation, legible_nets::models::mlp::MlpActivation::Tanh);
    let ArchSpec::Mlp(m) = spec("sb3_qrdqn_acrobot.zip") else {
        panic!()
    };
    assert_eq!((m.quantiles, m.actions), (7, 3));
    let ArchSpec::NatureCnn(c) = spec("sb3_dqn_cnn.zip") else {
        panic!()
    };
    assert_eq!(
        (c.channels, c.height, c.width, c.features, c.actions),
        (4, 44, 36, 64, 5)
    );
    let ArchSpec::NatureCnn(c) = spec("sb3_qrdqn_cnn.zip") else {
        panic!()
    };
    assert_eq!((c.hidden.clone(), c.quantiles, c.channels), (vec![32], 3, 3));
    let ArchSpec::NatureCnn(c) = spec("cleanrl_dqn_atari.cleanrl_model") else {
        panic!()
    };
    assert_eq!((c.height, c.width, c.actions), (84, 84, 6));
}

#[test]
fn a_static_batch_onnx_graph_runs_any_batch_in_chunks_of_it() {
    // Exported with a fixed [8, 4] input: 20 rows are 8 + 8 + 4 padded to 8.
    let path = dir().join("static_b8.onnx");
    let net = load_network(&path, None, &Device::Cpu).unwrap();
    let all = npy(&dir().join("static_b8.states.npy"));
    let want = npy(&dir().join("static_b8.q.npy"));
    for n in [20, 8, 3, 1] {
        let q = net.forward(&all.narrow(0, 0, n).unwrap()).unwrap();
        let d = legible_testing::max_abs_diff(&q, &want.narrow(0, 0, n).unwrap());
        assert!(d < TOL, "batch {n}: {d} off");
    }
}

#[test]
fn storages_that_do_not_hold_what_the_pickle_declares_are_refused() {
    for (file, want) in [
        (
            "half.pt",
            "holds 960 bytes but the pickle declares 480 F32 elements (1920 bytes)",
        ),
        (
            "longer.pt",
            "holds 1924 bytes but the pickle declares 480 F32 elements",
        ),
        ("removed.pt", "zip entry cleanrl_dqn_cartpole/data/0"),
        // Refused before anything of that size is allocated.
        ("huge.pt", "declares 1099511627776 F32 elements"),
    ] {
        let path = dir().join("storage").join(file);
        let e = load_network(&path, None, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains(want) && e.contains(file), "{file}: {e}");
    }
}
