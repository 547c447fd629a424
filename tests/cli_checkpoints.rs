//! SB3 and CleanRL checkpoints (`tests/fixtures/checkpoints/`, made by the
//! real libraries, `scripts/make_checkpoint_fixtures.py`) through the CLI:
//! `qvalues`, `inspect`, `act` and `convert`, channel-last frames, what
//! cannot be inferred. The library's side: crates/nets/tests/checkpoints.rs.
//!
//! Tolerance: 1e-5 absolute (measured: at most 9e-8; the networks are
//! untrained, |q| < 1, and a wrong layer, scale or quantile fold is off by
//! 1e-2 or more).

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use legible::nets::checkpoint::load_network;
use legible::policy::PolicySet;

const TOL: f64 = 1e-5;

fn dir() -> PathBuf {
    legible_testing::fixtures().join("checkpoints")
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

fn legible(args: &[&str]) -> std::process::Output {
    legible_testing::legible_command!().args(args).output().unwrap()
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
    assert!(legible_testing::max_abs_diff(&npy(&out), &npy(&dir().join("sb3_qrdqn_cnn.q.npy"))) < TOL);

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
    assert!(legible_testing::max_abs_diff(&q, &npy(&dir().join("sb3_qrdqn_cnn.q.npy"))) < TOL);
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
        let d = legible_testing::max_abs_diff(&net.forward(&hwc).unwrap(), &want);
        assert!(d < TOL, "{stem} network: {d} off");
        let set = PolicySet::load_models(std::slice::from_ref(&zip), &Device::Cpu).unwrap();
        let q = set.q_values(&hwc).unwrap().squeeze(1).unwrap();
        assert!(legible_testing::max_abs_diff(&q, &want) < TOL, "{stem} set");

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
        assert!(
            legible_testing::max_abs_diff(&npy(&out), &want) < TOL,
            "{stem} qvalues"
        );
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
    assert!(legible_testing::max_abs_diff(&net.forward(&hwc).unwrap(), &want) < TOL);

    // Neither layout: the error names what the network takes.
    let wrong = hwc.narrow(1, 0, 80).unwrap();
    let e = net.forward(&wrong).unwrap_err().to_string();
    assert!(
        e.contains("[N, 4, 84, 84]") && e.contains("channel-last [N, 84, 84, 4]"),
        "{e}"
    );
    std::fs::remove_dir_all(&tmp).ok();
}
