"""Actor-critic policies (SB3 PPO / A2C, CleanRL PPO, ONNX logits) in a
set beside a Q-network: their rows of ``q_values`` are ``log pi``, the
observer's action probabilities are the policies' own distributions,
``values`` gives the value heads (NaN for the Q-network), ``outputs``
says which is which, and a ``vecnormalize.pkl`` beside a zip normalises
raw observations (``tests/fixtures/actor_critic``, made by
``scripts/make_actor_critic_fixtures.py``)."""

import numpy as np

import legible
from conftest import FIXTURES

AC = FIXTURES / "actor_critic"


def test_a_mixed_set_gives_each_policy_its_own_answers():
    s = legible.PolicySet.load(FIXTURES / "sets" / "mixed_actor_critic.toml")
    assert s.outputs == ["q_values", "log_probs", "log_probs", "log_probs", "log_probs"]
    states = np.load(AC / "sb3_ppo_cartpole.states.npy")
    q = s.q_values(states)
    log_pi = np.load(AC / "sb3_ppo_cartpole.log_probs.npy")
    assert np.abs(q[1] - log_pi).max() < 1e-5
    out = s.act(states, "ppo", alpha=0.0)
    assert (out.actions == np.load(AC / "sb3_ppo_cartpole.actions.npy")).all()
    v = s.values(states)
    assert v.shape == (5, 16)
    assert np.isnan(v[0]).all() and np.isnan(v[4]).all()
    assert np.abs(v[1] - np.load(AC / "sb3_ppo_cartpole.values.npy")).max() < 1e-5
    assert s.values(states[0]).shape == (5,)


def test_a_q_network_set_has_no_values():
    s = legible.PolicySet.load(FIXTURES / "checkpoints" / "sb3_dqn_cartpole.zip")
    assert s.outputs == ["q_values"]
    assert s.values(np.zeros((2, 4), np.float32)) is None


def test_vecnormalize_beside_the_zip_normalises_raw_observations():
    s = legible.PolicySet.load(AC / "vecnorm" / "ppo.zip")
    q = s.q_values(np.load(AC / "vecnorm" / "raw.npy"))
    assert np.abs(q[0] - np.load(AC / "vecnorm" / "ppo.log_probs.npy")).max() < 1e-5
