"""legible.ray's Serve deployment on a real local Ray: HTTP answers equal
`legible serve`'s, handle answers equal the in-process package, requests
are batched, episodes go on across replicas, and bad input is a 4xx."""

import concurrent.futures as cf
import copy
import time

import numpy as np
import pytest
import requests

import legible
from conftest import SERVE_PORT, SET, post

BASE = f"http://127.0.0.1:{SERVE_PORT}"


@pytest.fixture(scope="module")
def served(local_ray):
    from ray import serve

    import legible.ray as lr

    serve.start(http_options={"host": "127.0.0.1", "port": SERVE_PORT})
    handle = serve.run(
        lr.build(str(SET), num_replicas=2, num_cpus=0.25, episode_lease_s=3.0, store_name="test-store"),
        name="legible",
        route_prefix="/",
    )
    batched = serve.run(
        lr.build(str(SET), num_replicas=1, num_cpus=0.25, max_batch_size=16, batch_wait_timeout_s=0.25),
        name="batched",
        route_prefix="/batched",
    )
    yield handle, batched
    serve.shutdown()
    local_ray.kill(lr.episode_store("test-store"))


@pytest.fixture(scope="module")
def s4():
    return legible.PolicySet.load(SET)


@pytest.fixture
def http():
    with requests.Session() as s:
        yield s


def replicas_of(handle, want=2, tries=60):
    """Every replica's stats, by asking until each has answered."""
    seen = {}
    for _ in range(tries):
        st = handle.stats.remote().result()
        seen[st["replica"]] = st
        if len(seen) >= want:
            break
    return seen


def same_answer(a, b):
    """Equal answers, the carried belief to within float64 rounding:
    `legible serve` parses JSON floats with serde_json's fast parser, which
    can be one ulp off (`float_roundtrip` is not enabled), Python's parser
    is exact, so a carried belief may differ by an ulp after a step."""
    a, b = copy.deepcopy(a), copy.deepcopy(b)
    sa, sb = a.pop("episode_state", None), b.pop("episode_state", None)
    assert a == b
    assert (sa is None) == (sb is None)
    if sa is not None:
        la, lb = sa["belief"].pop("log_p"), sb["belief"].pop("log_p")
        assert sa == sb
        np.testing.assert_allclose(la, lb, rtol=1e-14, atol=0)


def both(http, legible_server, path, body):
    """The same request to `legible serve` and to the Serve deployment."""
    a = post(http, legible_server + path, body)
    b = post(http, BASE + path, body)
    return a, b


def test_v1_act_answers_as_legible_serve(served, legible_server, http, states):
    bodies = [
        {"state": states[0].tolist(), "policy": "left"},
        {"state": states[1].tolist(), "policy": "far-right", "alpha": 3.0},
        {"state": states[2].tolist(), "policy": "right", "alpha": 0},
        {"states": states[3:9].tolist(), "policy": ["left", "right", "far-left", "far-right", "left", "left"]},
        {"states": states[9:12].tolist(), "policy": "right", "previous_action": [None, 1, 0]},
        {"state": [1, 2, 3, 4], "policy": "left", "model": "cartpole-targets"},
    ]
    for body in bodies:
        (sa, ja, _), (sb, jb, _) = both(http, legible_server, "/v1/act", body)
        assert sa == sb == 200, (ja, jb)
        assert ja == jb, body
    # ... and PolicySet.act's, in-process.
    pol = bodies[3]["policy"]
    want = legible.PolicySet.load(SET).act(states[3:9], pol)
    got = post(http, BASE + "/v1/act", bodies[3])[1]["results"]
    assert [r["action"] for r in got] == list(want.actions)
    np.testing.assert_array_equal(np.array([r["posterior"] for r in got], np.float32), want.posterior)
    np.testing.assert_array_equal(np.array([r["legibility"] for r in got], np.float32), want.legibility)
    # Byte-level too, for one answer: the same fields in the same order.
    ra = http.post(legible_server + "/v1/act", json=bodies[0]).text
    rb = http.post(BASE + "/v1/act", json=bodies[0]).text
    assert ra == rb


def test_client_carried_episode_answers_as_legible_serve_and_moves_between_them(
    served, legible_server, http, states
):
    sa, sb = {}, {}
    for t in range(8):
        body = {"state": states[t].tolist(), "policy": "far-left"}
        prev = 1 - t % 2 if t in (3, 5) else None
        if prev is not None:
            body["previous_action"] = prev
        (ca, ja, _) = post(http, legible_server + "/v1/act", dict(body, episode_state=sa))
        (cb, jb, _) = post(http, BASE + "/v1/act", dict(body, episode_state=sb))
        assert ca == cb == 200
        same_answer(ja, jb)
        sa, sb = ja["episode_state"], jb["episode_state"]
    # A state `legible serve` gave continues on Ray, and the other way round.
    body = {"state": states[8].tolist(), "policy": "far-left"}
    (_, ja, _) = post(http, legible_server + "/v1/act", dict(body, episode_state=sb))
    (_, jb, _) = post(http, BASE + "/v1/act", dict(body, episode_state=sa))
    assert ja["episode_state"]["step"] == jb["episode_state"]["step"] == 9
    same_answer(ja, jb)


def test_server_side_episode_answers_as_legible_serve(served, legible_server, http, states):
    eid = f"same-{time.time()}"
    for t in range(5):
        body = {"state": states[t].tolist(), "policy": "right", "episode": eid}
        (ca, ja, _), (cb, jb, _) = both(http, legible_server, "/v1/act", body)
        assert ca == cb == 200 and ja == jb
    assert jb["episode"] == {"id": eid, "step": 5}


def test_kserve_answers_as_legible_serve(served, legible_server, http, states):
    for path in ("/v2/health/ready", "/v2/health/live", "/v2/models/cartpole-targets", "/v2/models/cartpole-targets/ready"):
        a, b = http.get(legible_server + path), http.get(BASE + path)
        assert a.status_code == b.status_code == 200
        assert a.json() == b.json(), path
    x = states[:3]
    st = {"name": "state", "shape": [3, 4], "datatype": "FP32", "data": x.ravel().tolist()}
    bodies = [
        {"inputs": [st]},
        {"id": "r1", "inputs": [st, {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["left"]}]},
        {
            "inputs": [
                dict(st, datatype="FP64", data=x.tolist()),
                {"name": "policy", "shape": [3], "datatype": "INT64", "data": [0, 2, 3]},
                {"name": "alpha", "shape": [1], "datatype": "FP64", "data": [2.5]},
            ],
            "outputs": [{"name": "legibility"}, {"name": "action"}, {"name": "q_values"}],
        },
        {"inputs": [st], "outputs": [{"name": "posteriors"}, {"name": "greedy_actions"}]},
    ]
    for body in bodies:
        for path in ("/v2/models/cartpole-targets/infer", "/v2/models/cartpole-targets/versions/1/infer"):
            (ca, ja, _), (cb, jb, _) = both(http, legible_server, path, body)
            assert ca == cb == 200, (ja, jb)
            assert ja == jb, body


def test_errors_are_4xx_as_legible_serve(served, legible_server, http, states):
    good = {"state": states[0].tolist(), "policy": "left"}
    st = {"name": "state", "shape": [1, 4], "datatype": "FP32", "data": [0, 0, 0, 0]}
    cases = [
        ("/v1/act", b"{not json"),
        ("/v1/act", b"[1, 2]"),
        ("/v1/act", {"state": [1, 2, 3], "policy": "left"}),
        ("/v1/act", {"state": [1, 2, 3, "x"], "policy": "left"}),
        ("/v1/act", {"state": [1, 2, 3, 1e39], "policy": "left"}),
        ("/v1/act", dict(good, policy="nope")),
        ("/v1/act", dict(good, alpha=-2)),
        ("/v1/act", dict(good, alpha=5e7)),
        ("/v1/act", dict(good, bogus=True)),
        ("/v1/act", dict(good, model="other")),
        ("/v1/act", dict(good, episode_state={"step": 1, "belief": {"log_p": [0, 0, 0, 0]}, "pending": None})),
        ("/v1/act", dict(good, episode_state={"step": 1, "belief": {"log_p": [-1.3862943611198906] * 4}, "pending": {"q": [1.0], "action": 0}})),
        ("/v1/act", {"states": [states[0].tolist()] * 65, "policy": "left"}),
        ("/v2/models/cartpole-targets/infer", {"inputs": [dict(st, shape=[1, 5])]}),
        ("/v2/models/cartpole-targets/infer", {"inputs": [st], "outputs": [{"name": "action"}]}),
        ("/v2/models/cartpole-targets/infer", {"inputs": [st, dict(st, name="policy", datatype="FP32")]}),
        ("/v2/models/nope/infer", {"inputs": [st]}),
        ("/v2/models/cartpole-targets/versions/7/infer", {"inputs": [st]}),
    ]
    for path, body in cases:
        (ca, ja, _), (cb, jb, _) = both(http, legible_server, path, body)
        assert 400 <= cb < 500, (path, body, jb)
        assert ca == cb, (path, body, ja, jb)
        assert isinstance(jb.get("error"), str) and jb["error"], jb
    assert http.get(BASE + "/nope").status_code == 404
    assert http.get(BASE + "/v1/act").status_code == 405
    big = b'{"state": [' + b"0," * (3 * 1024 * 1024) + b'0], "policy": "left"}'
    r = http.post(BASE + "/v1/act", data=big)
    assert r.status_code == 413 and "larger than the limit" in r.json()["error"]
    # ... and the deployment still answers.
    code, _, _ = post(http, BASE + "/v1/act", good)
    assert code == 200


def test_handle_equals_the_package(served, s4, states):
    handle, _ = served
    x = states[:50]
    got = handle.act.remote(x, "left").result()
    want = s4.act(x, "left")
    np.testing.assert_array_equal(got.actions, want.actions)
    np.testing.assert_array_equal(got.greedy_actions, want.greedy_actions)
    np.testing.assert_array_equal(got.posterior, want.posterior)
    np.testing.assert_array_equal(got.legibility, want.legibility)
    np.testing.assert_array_equal(got.q_values, want.q_values)
    np.testing.assert_array_equal(got.q_legible, want.q_legible)
    one = handle.act.remote(x[0], 3, alpha=2.0).result()
    want1 = s4.act(x[0], 3, alpha=2.0)
    assert one.actions == want1.actions and isinstance(one.actions, int)
    np.testing.assert_array_equal(one.posterior, want1.posterior)
    np.testing.assert_array_equal(handle.q_values.remote(x).result(), s4.q_values(x))
    np.testing.assert_array_equal(handle.q_values.remote(x[7]).result(), s4.q_values(x[7]))
    with pytest.raises(TypeError, match="float32"):
        handle.act.remote(x.astype(np.float64), "left").result()
    with pytest.raises(ValueError, match="no policy 'nope'"):
        handle.act.remote(x, "nope").result()


def test_handle_episode_of_50_steps_equals_the_episode(served, s4, states):
    handle, _ = served
    ep = s4.episode("right")
    st, sid, seen = None, f"handle-{time.time()}", set()
    for t in range(50):
        r = ep.step(states[t])
        a = handle.episode_step.remote(states[t], "right", episode_state=st).result()
        b = handle.episode_step.remote(states[t], "right", episode=sid).result()
        seen.update([a.replica, b.replica])
        for got in (a, b):
            assert got.actions == r.actions
            np.testing.assert_array_equal(got.posterior, r.posterior)
            np.testing.assert_array_equal(got.q_values, r.q_values)
        st = a.episode_state
        assert b.episode == {"id": sid, "step": t + 1}
    assert len(seen) == 2, "both replicas served steps"
    # The belief after the last step's observation equals the Episode's.
    (folded,) = legible._serve.advance(s4, [legible._serve.state_from_json(st, "s")], [None])
    np.testing.assert_allclose(np.exp(folded["belief"]["log_p"]), ep.belief, rtol=1e-12)


def test_http_episode_of_50_steps_across_replicas(served, s4, states, http):
    ep = s4.episode("left")
    eid, st, seen = f"http-{time.time()}", {}, {"id": set(), "carried": set()}
    for t in range(50):
        r = ep.step(states[t])
        body = {"state": states[t].tolist(), "policy": "left"}
        c1, j1, h1 = post(http, BASE + "/v1/act", dict(body, episode=eid))
        c2, j2, h2 = post(http, BASE + "/v1/act", dict(body, episode_state=st))
        assert c1 == c2 == 200
        seen["id"].add(h1["x-legible-replica"])
        seen["carried"].add(h2["x-legible-replica"])
        for j in (j1, j2):
            assert j["action"] == r.actions
            np.testing.assert_array_equal(np.asarray(j["posterior"], np.float32), r.posterior)
        st = j2["episode_state"]
    assert len(seen["id"]) == 2 and len(seen["carried"]) == 2


def test_concurrent_requests_become_one_engine_call(served, s4, states, http):
    _, batched = served
    before = batched.stats.remote().result()
    x = states[:16]
    futures = [batched.act.remote(x[i], "left") for i in range(16)]
    got = [f.result() for f in futures]
    after = batched.stats.remote().result()
    want = s4.act(x, "left")
    assert [g.actions for g in got] == list(want.actions)
    calls = after["engine_calls"] - before["engine_calls"]
    assert after["requests"] - before["requests"] == 16
    assert calls < 16 and after["largest_batch"] > 1, (before, after)
    # Over HTTP too.
    before = after
    with cf.ThreadPoolExecutor(16) as pool:
        codes = list(pool.map(lambda i: post(requests, BASE + "/batched/v1/act", {"state": x[i].tolist(), "policy": "right"})[0], range(16)))
    after = batched.stats.remote().result()
    assert codes == [200] * 16
    assert after["requests"] - before["requests"] == 16
    assert after["engine_calls"] - before["engine_calls"] < 16


def test_a_step_whose_replica_died_frees_its_episode_after_the_lease(served, http, states):
    import legible.ray as lr

    eid = f"lease-{time.time()}"
    body = {"state": states[0].tolist(), "policy": "left", "episode": eid}
    code, first, _ = post(http, BASE + "/v1/act", body)
    assert code == 200 and first["episode"]["step"] == 1
    # A replica checks the episode out and dies before it answers.
    store = lr.episode_store("test-store")
    status, _ = lr.ray.get(store.checkout.remote([eid], [0.0]))
    assert status == "ok"
    code, busy, _ = post(http, BASE + "/v1/act", body)
    assert code == 409 and "in use by another request" in busy["error"]
    time.sleep(3.5)
    code, later, _ = post(http, BASE + "/v1/act", body)
    assert code == 200 and later["episode"]["step"] == 2, later


def test_a_dead_episode_store_is_restarted_and_says_so(served, http, states):
    import legible.ray as lr

    eid = f"store-{time.time()}"
    body = {"state": states[0].tolist(), "policy": "left", "episode": eid}
    assert post(http, BASE + "/v1/act", body)[0] == 200
    store = lr.episode_store("test-store")
    lr.ray.kill(store, no_restart=False)
    deadline, codes = time.time() + 60, []
    while time.time() < deadline:
        code, j, _ = post(http, BASE + "/v1/act", body)
        codes.append(code)
        if code == 200:
            break
        assert code == 503 and "episode store" in j["error"], j
        time.sleep(0.5)
    # Restarted empty: the id-keyed episode starts over (the documented
    # limit), client-carried ones never depended on it; the store says so.
    assert codes[-1] == 200 and j["episode"]["step"] == 1
    assert lr.ray.get(lr.episode_store("test-store").stats.remote())["restarted"] is True
