//! Actor-critic policies loaded as they are: each file of
//! `tests/fixtures/actor_critic/` (made by the real libraries,
//! `scripts/make_actor_critic_fixtures.py`: SB3 PPO / A2C MlpPolicy and
//! CnnPolicy zips, CleanRL `ppo.py` / `ppo_atari.py` agents, an ONNX
//! export of logits) is loaded with its architecture inferred, run on its
//! `NAME.states.npy`, and compared with the library's own `log pi(a | s)`
//! (`NAME.log_probs.npy`) and `V(s)` (`NAME.values.npy`); SB3's greedy
//! actions (`NAME.actions.npy`) are the argmax; `Box` and `MultiDiscrete`
//! action spaces are refused by name. Through a policy set:
//! crates/policy/tests/actor_critic.rs.
//!
//! Tolerance: 1e-5 absolute (the parity figures each case prints are
//! below 1e-6; a wrong activation, scale or head is off by 1e-2 or more).

use candle_core::{DType, Device, Tensor};
use legible_nets::checkpoint::{load_network, ModelFile, Weights};
use legible_nets::models::actor_critic::ActorCriticLayout;
use legible_nets::models::ArchSpec;
use legible_nets::Outputs;
use legible_testing::{fixtures, max_abs_diff, npy};

const TOL: f64 = 1e-5;

/// Every fixture, with whether it has a value head.
const FILES: &[(&str, bool)] = &[
    ("sb3_ppo_cartpole.zip", true),
    ("sb3_a2c_separate.zip", true),
    ("sb3_ppo_cnn.zip", true),
    ("sb3_ppo_cnn_separate.zip", true),
    ("cleanrl_ppo_cartpole.cleanrl_model", true),
    ("cleanrl_ppo_atari.cleanrl_model", true),
    ("ppo_actor_logits.onnx", false),
];

fn dir() -> std::path::PathBuf {
    fixtures().join("actor_critic")
}

fn stem(file: &str) -> &str {
    file.rsplit_once('.').map_or(file, |(s, _)| s)
}

fn states(file: &str) -> Tensor {
    let t = npy(&dir().join(format!("{}.states.npy", stem(file))));
    legible_core::arrays::coerce("states", t, DType::F32).unwrap()
}

#[test]
fn every_policy_gives_the_log_probs_and_values_its_library_computed() {
    for &(file, has_values) in FILES {
        let path = dir().join(file);
        let net = load_network(&path, None, &Device::Cpu).unwrap_or_else(|e| panic!("{file}: {e:#}"));
        assert_eq!(net.outputs(), Outputs::LogProbs, "{file}");
        let s = states(file);
        let log_pi = net.forward(&s).unwrap();
        let want = npy(&dir().join(format!("{}.log_probs.npy", stem(file))));
        let d = max_abs_diff(&log_pi, &want);
        let v = net.values(&s).unwrap();
        assert_eq!(v.is_some(), has_values, "{file}");
        let dv = v.map_or(0.0, |v| {
            max_abs_diff(&v, &npy(&dir().join(format!("{}.values.npy", stem(file)))))
        });
        println!("{file}: log pi {d:.2e}, V {dv:.2e}");
        assert!(d < TOL && dv < TOL, "{file}: log pi {d}, V {dv} off");
        let actions = dir().join(format!("{}.actions.npy", stem(file)));
        if actions.exists() {
            let greedy = log_pi.argmax(1).unwrap().to_dtype(DType::I64).unwrap();
            let want = npy(&actions).to_vec1::<i64>().unwrap();
            assert_eq!(greedy.to_vec1::<i64>().unwrap(), want, "{file}: SB3's predict");
        }
    }
}

#[test]
fn channel_last_frames_give_the_same_answers() {
    let path = dir().join("sb3_ppo_cnn.zip");
    let net = load_network(&path, None, &Device::Cpu).unwrap();
    let chw = states("sb3_ppo_cnn.zip");
    let hwc = chw.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap();
    let d = max_abs_diff(&net.forward(&hwc).unwrap(), &net.forward(&chw).unwrap());
    assert!(d < 1e-6, "{d}");
}

#[test]
fn the_inferred_architectures_are_what_the_libraries_built() {
    let spec = |f: &str| {
        let path = dir().join(f);
        let ArchSpec::ActorCritic(c) = Weights::read(&path, ModelFile::of(&path).unwrap())
            .unwrap()
            .infer(&path)
            .unwrap()
            .spec
        else {
            panic!("{f}: not an actor-critic spec")
        };
        c
    };
    let c = spec("sb3_a2c_separate.zip");
    assert_eq!(
        (c.pi_hidden.clone(), c.vf_hidden.clone()),
        (vec![24], vec![16, 8])
    );
    assert_eq!(c.activation, legible_nets::models::mlp::MlpActivation::Relu);
    let c = spec("sb3_ppo_cartpole.zip");
    assert_eq!(
        (c.input.clone(), c.pi_hidden.clone(), c.vf_hidden.clone()),
        (vec![4], vec![32, 32], vec![32, 32])
    );
    let c = spec("sb3_ppo_cnn.zip");
    assert_eq!(
        (c.input.clone(), c.cnn_features, c.pi_hidden.clone()),
        (vec![3, 36, 40], Some(32), vec![16])
    );
    assert!(!c.separate_trunks);
    assert!(spec("sb3_ppo_cnn_separate.zip").separate_trunks);
    let c = spec("cleanrl_ppo_atari.cleanrl_model");
    assert_eq!(
        (c.layout, c.input.clone(), c.actions),
        (ActorCriticLayout::Cleanrl, vec![4, 84, 84], 6)
    );
}

#[test]
fn box_and_multidiscrete_action_spaces_are_refused_by_name() {
    for (file, name) in [("ppo_box.zip", "Box"), ("ppo_multidiscrete.zip", "MultiDiscrete")] {
        let path = dir().join("refused").join(file);
        let e = format!("{:#}", load_network(&path, None, &Device::Cpu).unwrap_err());
        assert!(
            e.contains(&format!("an SB3 PPO model with a {name} action space"))
                && e.contains("Discrete action spaces only"),
            "{file}: {e}"
        );
    }
}

#[test]
fn an_output_that_contradicts_the_file_is_refused() {
    let e = legible_nets::load_network_as(
        &dir().join("sb3_ppo_cartpole.zip"),
        None,
        Some(Outputs::QValues),
        None,
        &Device::Cpu,
    )
    .unwrap_err();
    assert!(
        format!("{e:#}").contains("the file's network gives log-probabilities"),
        "{e:#}"
    );
    // The ONNX export of logits, read as Q-values when told so.
    let net = legible_nets::load_network_as(
        &dir().join("ppo_actor_logits.onnx"),
        None,
        Some(Outputs::QValues),
        None,
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(net.outputs(), Outputs::QValues);
}

#[test]
fn a_vecnormalize_pkl_beside_the_zip_normalises_raw_observations() {
    let vn = dir().join("vecnorm");
    let net = load_network(&vn.join("ppo.zip"), None, &Device::Cpu).unwrap();
    let raw = npy(&vn.join("raw.npy"));
    let d = max_abs_diff(&net.forward(&raw).unwrap(), &npy(&vn.join("ppo.log_probs.npy")));
    let dv = max_abs_diff(
        &net.values(&raw).unwrap().unwrap(),
        &npy(&vn.join("ppo.values.npy")),
    );
    println!("vecnorm/ppo.zip on raw observations: log pi {d:.2e}, V {dv:.2e}");
    assert!(d < TOL && dv < TOL, "{d} {dv}");
    // The same policy without its statistics answers differently: what
    // users hit silently before.
    let tmp = std::env::temp_dir().join(format!("legible-vn-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    std::fs::copy(vn.join("ppo.zip"), tmp.join("ppo.zip")).unwrap();
    let bare = load_network(&tmp.join("ppo.zip"), None, &Device::Cpu).unwrap();
    assert!(max_abs_diff(&bare.forward(&raw).unwrap(), &npy(&vn.join("ppo.log_probs.npy"))) > 1e-3);
    // Named explicitly; and statistics that do not fit the policy.
    let stats = vn.join("vecnormalize.pkl");
    let named =
        legible_nets::load_network_as(&tmp.join("ppo.zip"), None, None, Some(&stats), &Device::Cpu).unwrap();
    assert!(max_abs_diff(&named.forward(&raw).unwrap(), &net.forward(&raw).unwrap()) == 0.0);
    let e = legible_nets::load_network_as(
        &dir().join("sb3_ppo_cnn.zip"),
        None,
        None,
        Some(&stats),
        &Device::Cpu,
    )
    .unwrap_err();
    assert!(
        format!("{e:#}").contains("normalises observations of shape [4]"),
        "{e:#}"
    );
    std::fs::remove_dir_all(&tmp).unwrap();
}
