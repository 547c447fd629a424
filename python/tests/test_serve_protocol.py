"""legible.ray's protocol layer without Ray (legible._serve): the engine
batch equals PolicySet.act, the episode update equals the in-process
Episode, the episode table's rules, and the request checks."""

import math

import numpy as np
import pytest

import legible
from legible import _serve as wire
from conftest import TARGETS


@pytest.fixture(scope="module")
def s4():
    return legible.PolicySet.load(TARGETS / "set.toml")


@pytest.fixture(scope="module")
def m(s4):
    return wire.ModelInfo.of(s4)


@pytest.fixture(scope="module")
def states():
    return np.load(TARGETS / "states.npy")


def test_new_extension_methods(s4, states):
    c = s4.num_policies
    assert s4.log_prior.dtype == np.float64 and s4.log_prior.shape == (c,)
    np.testing.assert_allclose(np.exp(s4.log_prior), [1 / c] * c)
    assert s4.forgetting == 1.0
    assert s4.form == "separate networks, stacked into one pass"
    r = s4.act(states[:5], "left")
    assert r.posteriors.shape == (5, c, s4.num_actions)
    np.testing.assert_allclose(r.posteriors.sum(axis=1), 1.0, rtol=1e-5)
    # The posterior of the action taken is the full posterior's column.
    np.testing.assert_array_equal(r.posterior, r.posteriors[np.arange(5), :, r.actions])
    # Per-row policies equal one call per policy.
    pol = ["left", "right", 0, 3, "far-right"]
    mixed = s4.act(states[:5], pol)
    for i, p in enumerate(pol):
        one = s4.act(states[i : i + 1], p)
        assert mixed.actions[i] == one.actions[0]
        np.testing.assert_array_equal(mixed.posterior[i], one.posterior[0])
    with pytest.raises(ValueError, match=r"policy\[1\]: .*'nope'"):
        s4.act(states[:2], ["left", "nope"])
    with pytest.raises(ValueError, match="2 policies for 3 states"):
        s4.act(states[:3], ["left", "right"])


def test_log_prior_is_the_prior(s4, states):
    uniform = s4.act(states[:20], "left")
    explicit = s4.act(states[:20], "left", log_prior=s4.log_prior)
    np.testing.assert_array_equal(uniform.actions, explicit.actions)
    np.testing.assert_allclose(uniform.posterior, explicit.posterior, rtol=1e-6)
    # A sure prior: the posterior stays on that policy.
    sure = np.full(4, -np.inf)
    sure[2] = 0.0
    r = s4.act(states[:3], "left", log_prior=sure)
    np.testing.assert_array_equal(r.posterior[:, 2], 1.0)
    with pytest.raises(ValueError, match="log_prior: row 0: probabilities sum"):
        s4.act(states[:1], "left", log_prior=np.zeros(4))
    with pytest.raises(ValueError, match=r"shape \[4\]"):
        s4.act(states[:2], "left", log_prior=np.zeros(3))
    with pytest.raises(TypeError, match="float64"):
        s4.act(states[:2], "left", log_prior=np.zeros(4, np.float32))


def test_observe_steps_like_episode(s4, states):
    ep = s4.episode("right")
    log_b = s4.log_prior
    for t in range(30):
        r = ep.step(states[t])
        mine = s4.act(states[t], "right", log_prior=log_b)
        assert mine.actions == r.actions
        np.testing.assert_array_equal(mine.posterior, r.posterior)
        log_b = s4.observe(log_b, mine.q_values, mine.actions)
        np.testing.assert_allclose(np.exp(log_b), ep.belief, rtol=1e-12, atol=1e-300)
    with pytest.raises(ValueError, match="out of range"):
        s4.observe(s4.log_prior, mine.q_values, 7)
    with pytest.raises(ValueError, match="q_values must have shape"):
        s4.observe(s4.log_prior, np.zeros((3, 2), np.float32), 0)


def test_compute_batches_equal_act(s4, states):
    jobs = [
        wire.Job(states[0:3], np.array([1, 1, 1])),
        wire.Job(states[3:4], np.array([2]), alpha=3.0),
        wire.Job(states[4:9], np.array([0, 1, 2, 3, 0])),
    ]
    outs = wire.compute(s4, jobs)
    for j, o in zip(jobs, outs):
        want = s4.act(j.states, j.pursued, alpha=j.alpha, log_prior=s4.log_prior)
        np.testing.assert_array_equal(o.action, want.actions)
        np.testing.assert_array_equal(o.greedy, want.greedy_actions)
        np.testing.assert_array_equal(o.posterior, want.posterior)
        np.testing.assert_array_equal(o.q, np.transpose(want.q_values, (1, 0, 2)))
    # A bad job fails alone.
    bad = wire.Job(np.full((1, 4), np.nan, np.float32), np.array([0]))
    outs = wire.compute(s4, [jobs[0], bad, jobs[2]])
    assert isinstance(outs[1], wire.ApiError) and outs[1].status == 400
    assert isinstance(outs[0], wire.Output) and isinstance(outs[2], wire.Output)


def test_episode_state_round_trip_and_advance(s4, states):
    st = wire.new_state(s4.log_prior)
    ep = s4.episode("left")
    for t in range(10):
        (st,) = wire.advance(s4, [st], [None])
        if t:
            np.testing.assert_allclose(np.exp(st["belief"]["log_p"]), ep.belief, rtol=1e-12)
        r = ep.step(states[t])
        out = wire.compute(s4, [wire.Job(states[t : t + 1], np.array([1]), log_prior=np.array([st["belief"]["log_p"]]))])[0]
        assert int(out.action[0]) == r.actions
        st = wire.record(st, out.q[0], int(out.action[0]))
        # Through JSON and back: the same state (float32 Q-values exact).
        back = wire.state_from_json(wire.loads(wire.dumps(wire.state_to_json(st))), "episode_state[0]")
        assert back == st
    assert st["step"] == 10


def test_episode_state_checks(s4):
    st = wire.new_state(s4.log_prior)
    with pytest.raises(wire.ApiError, match="unknown field `x`"):
        wire.state_from_json({"step": 0, "belief": {"log_p": [0.0]}, "x": 1}, "episode_state[0]")
    with pytest.raises(wire.ApiError, match="missing field `belief`"):
        wire.state_from_json({"step": 0}, "episode_state[0]")
    bad = dict(st, belief={"log_p": [0.0, 0.0, 0.0, 0.0]})
    with pytest.raises(legible.LegibleValueError, match="row 0: .*probabilities sum to 4"):
        wire.advance(s4, [bad], [None])
    short = dict(st, pending={"q": [1.0, 2.0], "action": 0})
    with pytest.raises(legible.LegibleValueError, match="pending.q has 2 values"):
        wire.advance(s4, [short], [None])
    far = dict(st, pending={"q": [0.0] * 8, "action": 0})
    with pytest.raises(legible.LegibleValueError, match="row 1: .*'previous_action': action 9 out of range"):
        wire.advance(s4, [None, far], [None, 9])


def test_episode_table_rules(monkeypatch):
    now = [1000.0]
    monkeypatch.setattr(wire.time, "monotonic", lambda: now[0])
    t = wire.EpisodeTable(max_episodes=2, ttl_s=10, lease_s=5)
    prior = [math.log(0.5)] * 2
    (a,) = t.checkout(["a"], prior)
    with pytest.raises(wire.Busy):
        t.checkout(["a"], prior)
    t.finish([("a", dict(a, step=1))])
    assert t.checkout(["a"], prior)[0]["step"] == 1
    t.release(["a"])
    # A checkout never finished (its replica died) lapses after the lease.
    t.checkout(["a"], prior)
    now[0] += 6
    assert t.checkout(["a"], prior)[0]["step"] == 1
    assert t.stats()["lapsed"] == 1
    t.finish([("a", dict(a, step=2))])
    # All or nothing: a busy id releases the ones this call took.
    t.checkout(["b"], prior)
    with pytest.raises(wire.Busy):
        t.checkout(["a", "b"], prior)
    assert t.checkout(["a"], prior)[0]["step"] == 2
    t.finish([("a", dict(a, step=2))])
    t.release(["b"])
    # LRU eviction ("b" was used least recently), then the time-to-live.
    t.checkout(["c"], prior)
    t.release(["c"])
    assert t.get("b") is None and t.get("a")["step"] == 2 and len(t) == 2
    assert t.stats()["evicted"] == 1
    now[0] += 11
    assert t.checkout(["a"], prior)[0]["step"] == 0
    assert t.stats()["expired"] >= 1


def test_act_request_checks(m):
    ok = wire.parse_act(m, b'{"state": [0.01, 0.02, 0.03, 0.04], "policy": "left"}')
    assert ok.single and ok.job.states.dtype == np.float32 and ok.names == ["left"]
    cases = [
        (b"{", "malformed request body"),
        (b'{"state": [1, 2, 3, 4], "policy": "left", "bogus": 1}', "unknown field `bogus`"),
        (b'{"state": [1, 2, 3], "policy": "left"}', "state: expected 4 elements"),
        (b'{"state": [1, 2, 3, true], "policy": "left"}', r"state\[3\]: expected a number, got the boolean true"),
        (b'{"state": [1, 2, 3, 1e39], "policy": "left"}', r"state\[3\]: .* is not a finite float32 value"),
        (b'{"state": [1, 2, 3, NaN], "policy": "left"}', "malformed request body"),
        (b'{"state": [1, 2, 3, 4], "policy": "nope"}', "policy: no policy 'nope'"),
        (b'{"state": [1, 2, 3, 4]}', "missing `policy`"),
        (b'{"state": [1, 2, 3, 4], "policy": "left", "alpha": -1}', "finite and >= 0, got -1"),
        (b'{"state": [1, 2, 3, 4], "policy": "left", "alpha": 2e6}', "alpha: 2e6 is past the largest"),
        (b'{"states": [], "policy": "left"}', "the batch is empty"),
        (b'{"state": [1, 2, 3, 4], "states": [[1, 2, 3, 4]]}', "not both"),
        (b'{"states": [[1, 2, 3, 4]], "policy": "left", "episode": "e"}', "give an array of one per row"),
        (b'{"state": [1, 2, 3, 4], "policy": "left", "episode": "e", "episode_state": {}}', "not both"),
        (b'{"state": [1, 2, 3, 4], "policy": "left", "episode": ""}', "empty episode id"),
        (b'{"state": [1, 2, 3, 4], "policy": "left", "episode_state": 3}', "expected the object"),
        (b'{"state": [1, 2, 3, 4], "policy": "left", "state": [1, 2, 3, 4]}', "duplicate field `state`"),
    ]
    for body, msg in cases:
        with pytest.raises(wire.ApiError, match=msg) as e:
            wire.parse_act(m, body)
        assert e.value.status == 400, body


def test_infer_request_checks(m):
    state = {"name": "state", "shape": [2, 4], "datatype": "FP32", "data": [[0, 0, 0, 0], [1, 1, 1, 1]]}
    r = wire.parse_infer(m, {"inputs": [state]})
    assert r.state_only and r.outputs == list(wire.STATE_ONLY_OUTPUTS)
    pol = {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["left"]}
    r = wire.parse_infer(m, {"inputs": [state, pol], "outputs": [{"name": "action"}]})
    assert not r.state_only and r.outputs == ["action"] and list(r.job.pursued) == [1, 1]
    cases = [
        ({"inputs": [dict(state, shape=[2, 3])]}, "the set takes \\[B, 4\\]"),
        ({"inputs": [dict(state, data=[0] * 7)]}, "holds 8 values, data has 7"),
        ({"inputs": [state, state]}, "given twice"),
        ({"inputs": [dict(state, name="x")]}, "unknown input 'x'"),
        ({"inputs": [state], "outputs": [{"name": "action"}]}, "needs input 'policy'"),
        ({"inputs": [state, dict(pol, data=["nope"])]}, "no policy 'nope'"),
        ({"inputs": [dict(state, datatype="BOOL")]}, "datatype BOOL is not accepted"),
        ({"inputs": [dict(state, parameters={"binary_data_size": 32}, data=None)]}, "binary tensor data"),
        ({"inputs": [state, pol], "parameters": {"sequence_id": 1}}, "sequence extension"),
        ({}, "missing field `inputs`"),
    ]
    for body, msg in cases:
        with pytest.raises(wire.ApiError, match=msg) as e:
            wire.parse_infer(m, body)
        assert e.value.status == 400, body


def test_float32_json_is_shortest(s4, states):
    out = wire.compute(s4, [wire.Job(states[:1], np.array([1]))])[0]
    row = wire.act_row(out, 0, "left", None)
    text = wire.dumps(row).decode()
    for x in out.posterior[0]:
        assert str(x) in text  # numpy's shortest float32 repr, as serde_json writes it
    parsed = wire.loads(text)
    np.testing.assert_array_equal(np.asarray(parsed["posterior"], np.float32), out.posterior[0])


def test_legible_ray_without_ray_says_how_to_install():
    try:
        import ray  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("Ray is installed here (python/tests_ray tests legible.ray)")
    with pytest.raises(ImportError, match=r"pip install legible\[ray\]"):
        import legible.ray  # noqa: F401
