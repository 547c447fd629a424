"""SB3's predict call on a legible agent."""

import numpy as np
import pytest

import legible
from conftest import CARTPOLE3, TARGETS


@pytest.fixture(scope="module")
def s3():
    return legible.PolicySet.load(CARTPOLE3)


def test_predict_single_and_batch(s3):
    states = np.load(TARGETS / "states.npy")
    agent = s3.agent("left", alpha=1.0)
    action, state = agent.predict(states[0], deterministic=True)
    assert state is None
    assert isinstance(action, np.ndarray) and action.shape == () and action.dtype == np.int64
    assert int(action) == s3.act(states[0], "left").actions
    actions, _ = agent.predict(states, deterministic=True)
    np.testing.assert_array_equal(actions, s3.act(states, "left").actions)


def test_predict_positional_call_as_sb3(s3):
    states = np.load(TARGETS / "states.npy")
    agent = s3.agent("right")
    a1, _ = agent.predict(states, None, None, True)
    a2, _ = agent.predict(states, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    sampled, _ = agent.predict(states)
    assert sampled.shape == (64,) and set(np.unique(sampled)) <= {0, 1}


def test_sequential_agent_matches_episode_and_resets(s3):
    states = np.load(TARGETS / "states.npy")
    agent = s3.agent("left", sequential=True)
    ep = s3.episode("left", n=2)
    for t in range(4):
        batch = states[2 * t : 2 * t + 2]
        a, _ = agent.predict(batch, deterministic=True)
        np.testing.assert_array_equal(a, ep.step(batch).actions)
    # episode_start resets env 1 only: it then acts as a fresh episode.
    fresh = s3.episode("left")
    batch = states[20:22]
    a, _ = agent.predict(batch, episode_start=np.array([False, True]), deterministic=True)
    assert a[1] == fresh.step(batch[1]).actions
    with pytest.raises(ValueError, match="episode_start"):
        agent.predict(batch, episode_start=np.array([True, False, True]), deterministic=True)


def test_agent_argument_errors(s3):
    with pytest.raises(ValueError, match="sample_tau"):
        s3.agent("left", sample_tau=0.0)
    with pytest.raises(ValueError):
        s3.agent("nope")
