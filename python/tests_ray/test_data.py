"""legible.ray.BatchPredictor on Ray Data: map_batches over 10,000
CartPole states equals PolicySet.act on the same states."""

import numpy as np
import pytest

import legible
from conftest import SET


@pytest.fixture(scope="module")
def s4():
    return legible.PolicySet.load(SET)


@pytest.fixture(scope="module")
def many(states):
    rng = np.random.default_rng(7)
    base = np.tile(states, (10_000 // len(states) + 1, 1))[:10_000]
    return (base + rng.normal(0, 0.05, base.shape)).astype(np.float32)


def test_map_batches_equals_act(local_ray, s4, many):
    import legible.ray as lr

    ds = local_ray.data.from_numpy(many)
    out = ds.map_batches(
        lr.BatchPredictor,
        fn_constructor_kwargs={"policies": str(SET), "policy": "left"},
        batch_size=1000,
        concurrency=2,
        num_cpus=0.5,
        batch_format="numpy",
    )
    rows = out.take_all()
    assert len(rows) == len(many)
    got_states = np.stack([r["data"] for r in rows])
    order = np.lexsort(got_states.T[::-1])
    want_order = np.lexsort(many.T[::-1])
    np.testing.assert_array_equal(got_states[order], many[want_order])
    want = s4.act(many[want_order], "left")
    np.testing.assert_array_equal(np.array([rows[i]["action"] for i in order]), want.actions)
    np.testing.assert_array_equal(np.array([rows[i]["greedy_action"] for i in order]), want.greedy_actions)
    np.testing.assert_array_equal(np.stack([rows[i]["posterior"] for i in order]), want.posterior)
    np.testing.assert_array_equal(np.array([rows[i]["legibility"] for i in order]), want.legibility)
    np.testing.assert_array_equal(np.stack([rows[i]["q_values"] for i in order]), np.transpose(want.q_values, (1, 0, 2)))


def test_state_only_columns_per_row_policies_and_legibility(local_ray, s4, many):
    import legible.ray as lr

    x = many[:2000]
    ds = local_ray.data.from_items([{"obs": x[i], "goal": ["left", "right"][i % 2], "ep": i // 100} for i in range(len(x))])
    per_row = ds.map_batches(
        lr.BatchPredictor,
        fn_constructor_kwargs={"policies": str(SET), "policy_column": "goal", "column": "obs"},
        batch_size=500,
        concurrency=1,
        num_cpus=0.5,
        batch_format="numpy",
    ).take_all()
    per_row.sort(key=lambda r: (r["ep"], tuple(r["obs"])))
    obs = np.stack([r["obs"] for r in per_row])
    goals = [str(r["goal"]) for r in per_row]
    want = s4.act(obs, goals)
    np.testing.assert_array_equal(np.array([r["action"] for r in per_row]), want.actions)
    state_only = local_ray.data.from_numpy(x).map_batches(
        lr.BatchPredictor,
        fn_constructor_kwargs={"policies": str(SET)},
        batch_size=500,
        concurrency=1,
        num_cpus=0.5,
        batch_format="numpy",
    ).take(3)
    r = s4.act(np.stack([s["data"] for s in state_only]), 0)
    np.testing.assert_array_equal(np.stack([s["posteriors"] for s in state_only]), np.transpose(r.posteriors, (0, 2, 1)))
    np.testing.assert_array_equal(np.stack([s["greedy_actions"] for s in state_only]), np.argmax(np.transpose(r.q_values, (1, 0, 2)), axis=2))
    # The paper's L, per state and per episode (20 episodes of 100 states).
    left = s4.act(x, "left").legibility.astype(np.float64)
    l_states = lr.legibility(local_ray.data.from_numpy(x), str(SET), "left", batch_size=500, num_cpus=0.5)
    assert l_states == pytest.approx(left.mean(), rel=1e-9)
    eps = local_ray.data.from_items([{"data": x[i], "ep": i // 100} for i in range(len(x))])
    l_eps = lr.legibility(eps, str(SET), "left", episode_column="ep", batch_size=500, num_cpus=0.5)
    assert l_eps == pytest.approx(left.reshape(20, 100).mean(axis=1).mean(), rel=1e-9)


def test_wrong_dtype_is_refused_unless_cast(local_ray, many):
    import legible.ray as lr

    p = lr.BatchPredictor(str(SET), policy="left")
    with pytest.raises(TypeError, match="cast=True"):
        p({"data": many[:4].astype(np.float64)})
    q = lr.BatchPredictor(str(SET), policy="left", cast=True)
    assert q({"data": many[:4].astype(np.float64)})["action"].shape == (4,)
    with pytest.raises(ValueError, match="which column"):
        p({"a": many[:4], "b": many[:4]})
