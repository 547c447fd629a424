//! SB3 and CleanRL checkpoints loaded as they are: each file of
//! `tests/fixtures/checkpoints/` (made by the real libraries,
//! `scripts/make_checkpoint_fixtures.py`) is loaded with its architecture
//! inferred, run on its `NAME.states.npy`, and compared with the Q-values
//! the library computed (`NAME.q.npy`); then the same through a policy set
//! (stacked MLPs among them), the CLI and a spec override, and the errors.
//!
//! Tolerance: 1e-5 absolute (measured: at most 9e-8; the networks are
//! untrained, |q| < 1, and a wrong layer, scale or quantile fold is off by
//! 1e-2 or more).

mod common;

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use legible::checkpoint::{load_network, ModelFile, Weights};
use legible::models::ArchSpec;
use legible::policy::PolicySet;

const TOL: f64 = 1e-5;

const FILES: &[&str] = &[
    "sb3_dqn_cartpole.zip",
    "sb3_dqn_deep_tanh.zip",
    "sb3_qrdqn_acrobot.zip",
    "sb3_dqn_cnn.zip",
    "sb3_qrdqn_cnn.zip",
    "cleanrl_dqn_cartpole.cleanrl_model",
    "cleanrl_dqn_atari.cleanrl_model",
];

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/checkpoints")
}

fn stem(file: &str) -> &str {
    file.split('.').next().unwrap()
}

fn npy(path: &Path) -> Tensor {
    legible::arrays::read(path).unwrap().remove(0).1
}

fn states(file: &str, dtype: candle_core::DType) -> Tensor {
    let t = npy(&dir().join(format!("{}.states.npy", stem(file))));
    legible::arrays::coerce("states", t, dtype).unwrap()
}

#[test]
fn every_checkpoint_gives_the_q_values_its_library_computed() {
    for file in FILES {
        let path = dir().join(file);
        let net = load_network(&path, None, &Device::Cpu).unwrap_or_else(|e| panic!("{file}: {e:#}"));
        let q = net.forward(&states(file, net.input().dtype)).unwrap();
        let want = npy(&dir().join(format!("{}.q.npy", stem(file))));
        let d = common::max_abs_diff(&q, &want);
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
    assert_eq!(m.activation, legible::models::mlp::MlpActivation::Tanh);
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
fn a_set_of_checkpoints_stacks_and_a_spec_still_overrides() {
    let files: Vec<PathBuf> = ["sb3_dqn_cartpole.zip", "cleanrl_dqn_cartpole.cleanrl_model"]
        .iter()
        .map(|f| dir().join(f))
        .collect();
    // 64-64 and 120-84: run one after the other.
    let set = PolicySet::load_models(&files, &Device::Cpu).unwrap();
    assert!(matches!(set.form(), legible::policy::SetForm::Separate(_)));
    let q = set.q_values(&states(FILES[0], candle_core::DType::F32)).unwrap();
    assert_eq!(q.dims(), [16, 2, 2]);
    let sb3 = q.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    assert!(common::max_abs_diff(&sb3, &npy(&dir().join("sb3_dqn_cartpole.q.npy"))) < TOL);
    // Same-size MLPs from checkpoints stack, as ONNX and safetensors ones do.
    let same = [files[0].clone(), files[0].clone()];
    let set = PolicySet::load_models(&same, &Device::Cpu).unwrap();
    assert!(matches!(set.form(), legible::policy::SetForm::Stacked { .. }));
    assert_eq!(set.policies(), ["sb3_dqn_cartpole", "sb3_dqn_cartpole-2"]);
    let q = set.q_values(&states(FILES[0], candle_core::DType::F32)).unwrap();
    let second = q.narrow(1, 1, 1).unwrap().squeeze(1).unwrap();
    assert!(common::max_abs_diff(&second, &npy(&dir().join("sb3_dqn_cartpole.q.npy"))) < TOL);

    // The spec a user writes wins over inference; a wrong one names the key.
    let path = dir().join("cleanrl_dqn_cartpole.cleanrl_model");
    let spec =
        ArchSpec::parse_inline("{ kind = 'mlp', input = 4, hidden = [120, 84], actions = 2 }").unwrap();
    assert!(load_network(&path, Some(&spec), &Device::Cpu).is_ok());
    let wrong = ArchSpec::parse_inline("{ kind = 'mlp', input = 4, hidden = [64], actions = 2 }").unwrap();
    let e = load_network(&path, Some(&wrong), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("network.0.weight") && e.contains("[120, 4]"), "{e}");
}

fn legible(args: &[&str]) -> std::process::Output {
    common::legible_command().args(args).output().unwrap()
}

#[test]
fn the_cli_takes_checkpoints_in_qvalues_inspect_act_and_convert() {
    let tmp = std::env::temp_dir().join(format!("legible-checkpoints-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let zip = dir().join("sb3_qrdqn_cnn.zip");
    let states = dir().join("sb3_qrdqn_cnn.states.npy");
    let out = tmp.join("q.npy");
    let o = legible(&[
        "qvalues",
        zip.to_str().unwrap(),
        "-i",
        states.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(common::max_abs_diff(&npy(&out), &npy(&dir().join("sb3_qrdqn_cnn.q.npy"))) < TOL);

    let o = legible(&["inspect", zip.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for want in [
        "QR-DQN",
        "Box [3, 36, 36] uint8",
        "quantiles = 3",
        "arch = { kind = \"nature_cnn\"",
    ] {
        assert!(text.contains(want), "{want} not in\n{text}");
    }

    let cp = dir().join("sb3_dqn_cartpole.zip");
    let clean = dir().join("cleanrl_dqn_cartpole.cleanrl_model");
    let both = format!("{},{}", cp.display(), clean.display());
    let cp_states = dir().join("sb3_dqn_cartpole.states.npy");
    let o = legible(&[
        "act",
        "--policies",
        &both,
        "--policy",
        "sb3_dqn_cartpole",
        "-i",
        cp_states.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(String::from_utf8_lossy(&o.stdout).lines().count(), 16);

    // convert keeps the online network and what SB3's data says, so the
    // safetensors file loads without a spec too.
    let st = tmp.join("qr.safetensors");
    let o = legible(&["convert", zip.to_str().unwrap(), "--out", st.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let net = load_network(&st, None, &Device::Cpu).unwrap();
    let q = net
        .forward(&self::states("sb3_qrdqn_cnn.zip", candle_core::DType::F32))
        .unwrap();
    assert!(common::max_abs_diff(&q, &npy(&dir().join("sb3_qrdqn_cnn.q.npy"))) < TOL);
    std::fs::remove_dir_all(&tmp).ok();
}

#[test]
fn what_cannot_be_inferred_is_refused_naming_the_tensors() {
    let tmp = std::env::temp_dir().join(format!("legible-unknown-{}.safetensors", std::process::id()));
    let t = Tensor::zeros((3, 3, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
    candle_core::safetensors::save(&std::collections::HashMap::from([("encoder.weight", t)]), &tmp).unwrap();
    let o = legible(&["inspect", tmp.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("encoder.weight [3, 3, 3]") && err.contains("arch = {"),
        "{err}"
    );
    std::fs::remove_file(&tmp).ok();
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
        let d = common::max_abs_diff(&q, &want.narrow(0, 0, n).unwrap());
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

/// Channel-last frames `[N, H, W, C]`, as gymnasium image envs give them,
/// give the Q-values SB3 computes from them (its `obs_to_tensor` transposes
/// them, `maybe_transpose`): through the network, a set, and `qvalues` /
/// `act`. CleanRL's Atari network takes them too. A shape that is neither
/// layout is refused naming both.
#[test]
fn channel_last_frames_are_transposed_as_sb3_does() {
    let tmp = std::env::temp_dir().join(format!("legible-hwc-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    for stem in ["sb3_dqn_cnn", "sb3_qrdqn_cnn"] {
        let zip = dir().join(format!("{stem}.zip"));
        let hwc_path = dir().join(format!("{stem}.states_hwc.npy"));
        let want = npy(&dir().join(format!("{stem}.q_hwc.npy")));
        let hwc = legible::arrays::coerce("states", npy(&hwc_path), candle_core::DType::F32).unwrap();
        let net = load_network(&zip, None, &Device::Cpu).unwrap();
        assert_ne!(&hwc.dims()[1..], net.input().dims.as_slice());
        let d = common::max_abs_diff(&net.forward(&hwc).unwrap(), &want);
        assert!(d < TOL, "{stem} network: {d} off");
        let set = PolicySet::load_models(std::slice::from_ref(&zip), &Device::Cpu).unwrap();
        let q = set.q_values(&hwc).unwrap().squeeze(1).unwrap();
        assert!(common::max_abs_diff(&q, &want) < TOL, "{stem} set");

        let out = tmp.join(format!("{stem}.npy"));
        let o = legible(&[
            "qvalues",
            zip.to_str().unwrap(),
            "-i",
            hwc_path.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(common::max_abs_diff(&npy(&out), &want) < TOL, "{stem} qvalues");
        let o = legible(&[
            "act",
            "--policies",
            zip.to_str().unwrap(),
            "--policy",
            stem,
            "-i",
            hwc_path.to_str().unwrap(),
            "--json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert_eq!(String::from_utf8_lossy(&o.stdout).lines().count(), 3);
    }

    // CleanRL's Atari frames [4, 84, 84], given as [84, 84, 4].
    let file = "cleanrl_dqn_atari.cleanrl_model";
    let net = load_network(&dir().join(file), None, &Device::Cpu).unwrap();
    let chw = states(file, candle_core::DType::F32);
    let hwc = chw.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap();
    let want = npy(&dir().join("cleanrl_dqn_atari.q.npy"));
    assert!(common::max_abs_diff(&net.forward(&hwc).unwrap(), &want) < TOL);

    // Neither layout: the error names what the network takes.
    let wrong = hwc.narrow(1, 0, 80).unwrap();
    let e = net.forward(&wrong).unwrap_err().to_string();
    assert!(
        e.contains("[N, 4, 84, 84]") && e.contains("channel-last [N, 84, 84, 4]"),
        "{e}"
    );
    std::fs::remove_dir_all(&tmp).ok();
}
