//! SB3 and CleanRL checkpoints (`tests/fixtures/checkpoints/`, made by the
//! real libraries, `scripts/make_checkpoint_fixtures.py`) through a policy
//! set: stacked MLPs among them, and a spec override. The checkpoints alone:
//! crates/nets/tests/checkpoints.rs.
//!
//! Tolerance: 1e-5 absolute (measured: at most 9e-8; the networks are
//! untrained, |q| < 1, and a wrong layer, scale or quantile fold is off by
//! 1e-2 or more).

use std::path::PathBuf;

use candle_core::Device;
use legible_nets::checkpoint::load_network;
use legible_nets::models::ArchSpec;
use legible_policy::PolicySet;

const TOL: f64 = 1e-5;

use legible_testing::{checkpoint_states, checkpoints as dir, npy, CHECKPOINTS as FILES};

#[test]
fn a_set_of_checkpoints_stacks_and_a_spec_still_overrides() {
    let files: Vec<PathBuf> = ["sb3_dqn_cartpole.zip", "cleanrl_dqn_cartpole.cleanrl_model"]
        .iter()
        .map(|f| dir().join(f))
        .collect();
    // 64-64 and 120-84: run one after the other.
    let set = PolicySet::load_models(&files, &Device::Cpu).unwrap();
    assert!(matches!(set.form(), legible_policy::SetForm::Separate(_)));
    let q = set.q_values(&checkpoint_states(FILES[0])).unwrap();
    assert_eq!(q.dims(), [16, 2, 2]);
    let sb3 = q.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    assert!(legible_testing::max_abs_diff(&sb3, &npy(&dir().join("sb3_dqn_cartpole.q.npy"))) < TOL);
    // Same-size MLPs from checkpoints stack, as ONNX and safetensors ones do.
    let same = [files[0].clone(), files[0].clone()];
    let set = PolicySet::load_models(&same, &Device::Cpu).unwrap();
    assert!(matches!(set.form(), legible_policy::SetForm::Stacked { .. }));
    assert_eq!(set.policies(), ["sb3_dqn_cartpole", "sb3_dqn_cartpole-2"]);
    let q = set.q_values(&checkpoint_states(FILES[0])).unwrap();
    let second = q.narrow(1, 1, 1).unwrap().squeeze(1).unwrap();
    assert!(legible_testing::max_abs_diff(&second, &npy(&dir().join("sb3_dqn_cartpole.q.npy"))) < TOL);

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
