"""States in: dtype, shape and layout checks; outputs' shapes."""

import numpy as np
import pytest

import legible
from conftest import CARTPOLE3, MODELS, TARGETS


@pytest.fixture(scope="module")
def s3():
    return legible.PolicySet.load(CARTPOLE3)


def test_batch_and_single_shapes(s3):
    states = np.load(TARGETS / "states.npy")
    q = s3.q_values(states)
    assert q.shape == (3, 64, 2) and q.dtype == np.float32
    q1 = s3.q_values(states[5])
    assert q1.shape == (3, 2)
    np.testing.assert_array_equal(q1, q[:, 5])
    out = s3.act(states, "left")
    assert out.actions.shape == (64,) and out.actions.dtype == np.int64
    assert out.greedy_actions.shape == (64,)
    assert out.posterior.shape == (64, 3) and out.posterior.dtype == np.float32
    assert out.legibility.shape == (64,)
    assert out.q_values.shape == (3, 64, 2)
    assert out.q_legible.shape == (64, 2)
    assert len(out) == 64
    one = s3.act(states[5], "left")
    assert isinstance(one.actions, int) and isinstance(one.greedy_actions, int)
    assert one.posterior.shape == (3,)
    assert isinstance(one.legibility, float)
    assert one.actions == out.actions[5]


def test_q_values_match_each_model_alone(s3):
    states = np.load(TARGETS / "states.npy")
    q = s3.q_values(states)
    for c, path in enumerate(CARTPOLE3):
        alone = legible.Model.load(path).run(states)
        np.testing.assert_allclose(q[c], alone, atol=1e-5)


def test_wrong_dtype_is_a_type_error_naming_both(s3):
    x = np.zeros((2, 4), dtype=np.float64)
    with pytest.raises(TypeError) as e:
        s3.q_values(x)
    assert "float32" in str(e.value) and "float64" in str(e.value)
    assert isinstance(e.value, legible.LegibleError)
    with pytest.raises(TypeError):
        s3.act(np.zeros((2, 4), dtype=np.int64), 0)


def test_no_silent_cast_for_integer_states():
    g = legible.PolicySet.load(MODELS / "gridworld" / "set.toml")
    with pytest.raises(TypeError, match="int64"):
        g.act(np.array([3.0, 4.0]), "g0")
    with pytest.raises(TypeError, match="int64"):
        g.act(np.array([3, 4], dtype=np.int32), "g0")


def test_not_an_array(s3):
    with pytest.raises(TypeError, match="numpy.ndarray"):
        s3.q_values([[0.0, 0.0, 0.0, 0.0]])


def test_wrong_shape_names_the_expected_one(s3):
    with pytest.raises(ValueError) as e:
        s3.q_values(np.zeros((2, 5), dtype=np.float32))
    assert "[B, 4]" in str(e.value) and "[4]" in str(e.value)
    with pytest.raises(ValueError):
        s3.q_values(np.zeros((2, 2, 4), dtype=np.float32))
    with pytest.raises(ValueError, match="empty"):
        s3.q_values(np.zeros((0, 4), dtype=np.float32))


def test_non_contiguous_is_refused_not_copied(s3):
    x = np.zeros((4, 8), dtype=np.float32)[:, ::2]
    assert not x.flags["C_CONTIGUOUS"]
    with pytest.raises(ValueError, match="C-contiguous"):
        s3.q_values(x)
    # Fortran order of a 2-D batch is not C order either.
    with pytest.raises(ValueError, match="C-contiguous"):
        s3.q_values(np.asfortranarray(np.zeros((3, 4), dtype=np.float32)))


def test_read_only_input_is_read_in_place(s3):
    # A read-only buffer can only be read where it is: the call must
    # neither write it nor need a writable copy.
    states = np.load(TARGETS / "states.npy")
    ro = states.copy()
    ro.flags.writeable = False
    np.testing.assert_array_equal(s3.q_values(ro), s3.q_values(states))
    # A view into a larger buffer (contiguous rows 8..16) is read at its offset.
    np.testing.assert_array_equal(s3.q_values(states[8:16]), s3.q_values(states)[:, 8:16])


def test_policy_by_name_or_index(s3):
    states = np.load(TARGETS / "states.npy")
    a = s3.act(states, "right").actions
    np.testing.assert_array_equal(a, s3.act(states, 2).actions)
    with pytest.raises(ValueError, match="no policy 'nope'"):
        s3.act(states, "nope")
    with pytest.raises(ValueError, match="out of range"):
        s3.act(states, 3)
    with pytest.raises(TypeError):
        s3.act(states, 1.5)


def test_observer_and_alpha_overrides(s3):
    states = np.load(TARGETS / "states.npy")
    greedy = s3.act(states, "left", alpha=0.0)
    np.testing.assert_array_equal(greedy.actions, greedy.greedy_actions)
    eps = s3.act(states, "left", observer={"kind": "epsilon_greedy", "eps": 0.2})
    assert eps.posterior.shape == (64, 3)
    g = s3.act(states, "left", observer="greedy")
    assert np.all(np.isfinite(g.posterior))
    with pytest.raises(ValueError, match="tau"):
        s3.act(states, "left", observer={"kind": "boltzmann", "tau": -1.0})
    with pytest.raises(ValueError, match="unknown key"):
        s3.act(states, "left", observer={"kind": "boltzmann", "temperature": 1.0})
    with pytest.raises(ValueError):
        s3.act(states, "left", observer="softmax")
    with pytest.raises(ValueError):
        s3.act(states, "left", alpha=float("nan"))


def test_sampling_is_seeded(s3):
    states = np.load(TARGETS / "states.npy")
    a = s3.act(states, "left", sample=1.0, seed=7).actions
    b = s3.act(states, "left", sample=1.0, seed=7).actions
    np.testing.assert_array_equal(a, b)
    assert set(np.unique(a)) <= {0, 1}


def test_posteriors_are_distributions(s3):
    states = np.load(TARGETS / "states.npy")
    out = s3.act(states, "far-left")
    np.testing.assert_allclose(out.posterior.sum(axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(out.legibility, out.posterior[:, 0])


def test_legible_action_maximises_q_leg(s3):
    states = np.load(TARGETS / "states.npy")
    out = s3.act(states, "left", alpha=2.0)
    np.testing.assert_array_equal(out.actions, np.argmax(out.q_legible, axis=1))
    np.testing.assert_array_equal(out.greedy_actions, np.argmax(out.q_values[1], axis=1))
