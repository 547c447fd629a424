//! Actor-critic policies (`tests/fixtures/actor_critic/`, made by the real
//! libraries, `scripts/make_actor_critic_fixtures.py`) as policy-set
//! members beside a Q-network: each column of the set's Q tensor is the
//! network run alone (log pi for the actor-critic ones, within 1e-5 of the
//! library's), the observer's P^H(a | pi, s) of an actor-critic member is
//! its own distribution softmax(logits / tau), the value heads come out as
//! `values` (NaN where a member has none), and an epsilon-greedy observer
//! over actor-critic members is refused. The networks alone:
//! crates/nets/tests/actor_critic.rs.

use candle_core::{Device, Tensor, D};
use legible_nets::Outputs;
use legible_policy::PolicySet;
use legible_testing::{fixture_set, fixtures, max_abs_diff, npy};

const TOL: f64 = 1e-5;

fn states() -> Tensor {
    npy(&fixtures().join("actor_critic/sb3_ppo_cartpole.states.npy"))
}

#[test]
fn a_mixed_set_gives_each_member_its_own_answers() {
    let set = PolicySet::load(&fixture_set("mixed_actor_critic"), &Device::Cpu).unwrap();
    assert_eq!(
        set.outputs(),
        [
            Outputs::QValues,
            Outputs::LogProbs,
            Outputs::LogProbs,
            Outputs::LogProbs,
            Outputs::LogProbs
        ]
    );
    let s = states();
    let q = set.q_values(&s).unwrap();
    assert_eq!(q.dims(), [16, 5, 2]);
    let col = |c: usize| q.narrow(1, c, 1).unwrap().squeeze(1).unwrap();
    let want = npy(&fixtures().join("actor_critic/sb3_ppo_cartpole.log_probs.npy"));
    assert!(max_abs_diff(&col(1), &want) < TOL);
    let files = [
        "checkpoints/sb3_dqn_cartpole.zip",
        "actor_critic/sb3_ppo_cartpole.zip",
        "actor_critic/sb3_a2c_separate.zip",
        "actor_critic/cleanrl_ppo_cartpole.cleanrl_model",
        "actor_critic/ppo_actor_logits.onnx",
    ];
    for (c, f) in files.iter().enumerate() {
        let alone = legible_nets::load_network(&fixtures().join(f), None, &Device::Cpu).unwrap();
        assert!(max_abs_diff(&col(c), &alone.forward(&s).unwrap()) < TOL, "{f}");
    }

    // P^H(a | pi, s) of an actor-critic member: softmax(logits / tau).
    for tau in [1.0, 0.5, 3.0] {
        let head =
            legible_head::LegibilityHead::new(legible_head::ObserverModel::Boltzmann { tau }, 1.0).unwrap();
        let out = set.legibility(&q, &[1; 16], &head).unwrap();
        let probs = out.action_probs.narrow(1, 1, 1).unwrap().squeeze(1).unwrap();
        let e = (&want / tau).unwrap().exp().unwrap();
        let want = e.broadcast_div(&e.sum_keepdim(D::Minus1).unwrap()).unwrap();
        let d = max_abs_diff(&probs, &want);
        assert!(d < 1e-6, "tau {tau}: {d}");
    }
    // alpha = 0: the legible action is the policy's own mode.
    let head = set.head(Some(0.0)).unwrap();
    let out = set.legibility(&q, &[1; 16], &head).unwrap();
    let greedy: Vec<u32> = npy(&fixtures().join("actor_critic/sb3_ppo_cartpole.actions.npy"))
        .to_vec1::<i64>()
        .unwrap()
        .into_iter()
        .map(|a| a as u32)
        .collect();
    assert_eq!(out.legible_action, greedy);
}

#[test]
fn values_sit_beside_q_values_with_nan_for_members_without_a_value_head() {
    let set = PolicySet::load(&fixture_set("mixed_actor_critic"), &Device::Cpu).unwrap();
    assert!(set.has_values());
    let s = states();
    let v = set.values(&s).unwrap().unwrap();
    assert_eq!(v.dims(), [16, 5]);
    let host: Vec<Vec<f32>> = v.to_vec2().unwrap();
    assert!(host
        .iter()
        .all(|r| r[0].is_nan() && r[4].is_nan() && r[1..4].iter().all(|x| x.is_finite())));
    let want = npy(&fixtures().join("actor_critic/sb3_ppo_cartpole.values.npy"));
    assert!(max_abs_diff(&v.narrow(1, 1, 1).unwrap().squeeze(1).unwrap(), &want) < TOL);
    // Host states give the same.
    let flat: Vec<f32> = s.flatten_all().unwrap().to_vec1().unwrap();
    let host_v = set
        .values(legible_policy::States::F32(&flat, &[16, 4]))
        .unwrap()
        .unwrap();
    assert!(max_abs_diff(&host_v.narrow(1, 1, 3).unwrap(), &v.narrow(1, 1, 3).unwrap()) == 0.0);
    // A set of Q-networks has none.
    let dqn = PolicySet::load(&fixtures().join("checkpoints/sb3_dqn_cartpole.zip"), &Device::Cpu).unwrap();
    assert!(!dqn.has_values());
    assert!(dqn.values(&s).unwrap().is_none());
}

#[test]
fn an_epsilon_greedy_observer_over_an_actor_critic_member_is_refused() {
    let dir = std::env::temp_dir().join(format!("legible-ac-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let set = dir.join("eps.toml");
    let ppo = fixtures().join("actor_critic/sb3_ppo_cartpole.zip");
    std::fs::write(
        &set,
        format!(
            "[[policy]]\nname = \"ppo\"\nmodel = {:?}\n[observer]\nkind = \"epsilon_greedy\"\neps = 0.1\n",
            ppo.to_string_lossy()
        ),
    )
    .unwrap();
    let e = format!("{:#}", PolicySet::load(&set, &Device::Cpu).unwrap_err());
    assert!(
        e.contains("policy 'ppo' is an actor-critic policy") && e.contains("boltzmann"),
        "{e}"
    );
    // `output` without a model, and one that contradicts the file.
    std::fs::write(
        &set,
        format!(
            "[[policy]]\nname = \"ppo\"\nmodel = {:?}\noutput = \"q_values\"\n",
            ppo.to_string_lossy()
        ),
    )
    .unwrap();
    let e = format!("{:#}", PolicySet::load(&set, &Device::Cpu).unwrap_err());
    assert!(e.contains("`output` says Q-values"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_set_files_normalize_applies_vecnormalize_statistics() {
    let vn = fixtures().join("actor_critic/vecnorm");
    let dir = std::env::temp_dir().join(format!("legible-ac-norm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(vn.join("ppo.zip"), dir.join("ppo.zip")).unwrap();
    std::fs::copy(vn.join("vecnormalize.pkl"), dir.join("stats.pkl")).unwrap();
    let set = dir.join("set.toml");
    std::fs::write(
        &set,
        "[[policy]]\nname = \"ppo\"\nmodel = \"ppo.zip\"\nnormalize = \"stats.pkl\"\n",
    )
    .unwrap();
    let set = PolicySet::load(&set, &Device::Cpu).unwrap();
    let raw = npy(&vn.join("raw.npy"));
    let q = set.q_values(&raw).unwrap().squeeze(1).unwrap();
    let d = max_abs_diff(&q, &npy(&vn.join("ppo.log_probs.npy")));
    assert!(d < TOL, "{d}");
    // A statistics file that is not one: the error names it.
    std::fs::write(dir.join("stats.pkl"), b"not a pickle").unwrap();
    let e = format!(
        "{:#}",
        PolicySet::load(&dir.join("set.toml"), &Device::Cpu).unwrap_err()
    );
    assert!(
        e.contains("stats.pkl") && e.contains("not a VecNormalize statistics file"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
