"""The sequential observer: beliefs follow Bayes' rule step by step."""

import numpy as np
import pytest

import legible
from conftest import CARTPOLE3, TARGETS


@pytest.fixture(scope="module")
def s3():
    return legible.PolicySet.load(CARTPOLE3)


def test_first_step_equals_act_and_belief_is_its_posterior(s3):
    states = np.load(TARGETS / "states.npy")
    ep = s3.episode("left")
    np.testing.assert_allclose(ep.belief, [1 / 3] * 3)
    r = ep.step(states[0])
    a = s3.act(states[0], "left")
    assert r.actions == a.actions
    np.testing.assert_allclose(ep.belief, a.posterior, atol=1e-6)


def test_belief_follows_bayes_rule(s3):
    states = np.load(TARGETS / "states.npy")
    ep = s3.episode("right", alpha=1.0)
    belief = np.full(3, 1 / 3)
    for t in range(10):
        r = ep.step(states[t])
        q = r.q_values  # [C, A]
        p_a = np.exp(q - q.max(axis=1, keepdims=True))  # Boltzmann, tau 1
        p_a /= p_a.sum(axis=1, keepdims=True)
        belief = belief * p_a[:, r.actions]
        belief /= belief.sum()
        np.testing.assert_allclose(ep.belief, belief, rtol=1e-5, atol=1e-9)
    ep.reset()
    np.testing.assert_allclose(ep.belief, [1 / 3] * 3)


def test_many_episodes_at_once_are_independent(s3):
    states = np.load(TARGETS / "states.npy")
    many = s3.episode("left", n=4)
    assert many.num_episodes == 4 and many.belief.shape == (4, 3)
    singles = [s3.episode("left") for _ in range(4)]
    for t in range(5):
        batch = states[t * 4 : t * 4 + 4]
        r = many.step(batch)
        for i, e in enumerate(singles):
            ri = e.step(batch[i])
            assert ri.actions == r.actions[i]
    for i, e in enumerate(singles):
        np.testing.assert_allclose(many.belief[i], e.belief, atol=1e-12)
    many.reset(2)
    np.testing.assert_allclose(many.belief[2], [1 / 3] * 3)
    assert not np.allclose(many.belief[0], [1 / 3] * 3)


def test_episode_errors(s3):
    states = np.load(TARGETS / "states.npy")
    ep = s3.episode("left", n=2)
    with pytest.raises(ValueError, match="2 episodes"):
        ep.step(states[:3])
    with pytest.raises(ValueError, match="out of range"):
        ep.reset(5)
    with pytest.raises(ValueError):
        s3.episode("left", n=0)
    with pytest.raises(ValueError, match="forgetting"):
        s3.episode("left", forgetting=1.5)
    with pytest.raises(ValueError):
        s3.episode("nope")


def test_forgetting_tempers_old_evidence(s3):
    states = np.load(TARGETS / "states.npy")
    keep = s3.episode("left", forgetting=1.0)
    fade = s3.episode("left", forgetting=0.0)
    for t in range(6):
        keep.step(states[t])
        r = fade.step(states[t])
    # With lambda = 0 the belief is the last step's evidence alone.
    q = r.q_values
    p_a = np.exp(q - q.max(axis=1, keepdims=True))
    p_a /= p_a.sum(axis=1, keepdims=True)
    last = p_a[:, r.actions] / p_a[:, r.actions].sum()
    np.testing.assert_allclose(fade.belief, last, rtol=1e-5)
    assert not np.allclose(keep.belief, fade.belief)
