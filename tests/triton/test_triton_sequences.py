"""Triton's sequence extension through tritonclient's own `sequence_id`,
`sequence_start` and `sequence_end` arguments, over HTTP (binary and JSON)
and gRPC: a sequence's answers are the in-process `Episode`'s, step by
step; a step of a sequence that was never started or has ended is the
error Triton gives; other KServe clients' extra request fields are
ignored."""

import json
import urllib.error
import urllib.request

import numpy as np
import pytest
import tritonclient.grpc as grpcclient
import tritonclient.http as httpclient
from tritonclient.utils import InferenceServerException

import legible
from conftest import CARTPOLE

MODEL = "cartpole-targets"
POLICY = "left"


def states(n, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((n, 4)) * [0.5, 0.8, 0.1, 0.8]).astype(np.float32)


def http_inputs(state, binary):
    s = httpclient.InferInput("state", [1, 4], "FP32")
    s.set_data_from_numpy(state[None], binary_data=binary)
    p = httpclient.InferInput("policy", [1], "BYTES")
    p.set_data_from_numpy(np.array([POLICY], dtype=np.object_), binary_data=binary)
    return [s, p]


def grpc_inputs(state):
    s = grpcclient.InferInput("state", [1, 4], "FP32")
    s.set_data_from_numpy(state[None])
    p = grpcclient.InferInput("policy", [1], "BYTES")
    p.set_data_from_numpy(np.array([POLICY], dtype=np.object_))
    return [s, p]


def expected(xs):
    """(action, belief after the step) per step of the in-process Episode."""
    ep = legible.PolicySet.load(str(CARTPOLE)).episode(POLICY)
    out = []
    for x in xs:
        r = ep.step(x)
        out.append((int(np.asarray(r.actions).reshape(-1)[0]), np.array(ep.belief, dtype=np.float64)))
    return out


@pytest.mark.parametrize("binary", [True, False])
def test_an_http_sequence_is_the_in_process_episode(cartpole, binary):
    c = httpclient.InferenceServerClient(url=cartpole.http)
    xs = states(12, seed=1)
    for t, (x, (action, belief)) in enumerate(zip(xs, expected(xs))):
        r = c.infer(
            MODEL,
            http_inputs(x, binary),
            sequence_id=42,
            sequence_start=t == 0,
            sequence_end=t == len(xs) - 1,
        )
        assert int(r.as_numpy("action")[0]) == action, f"step {t}"
        np.testing.assert_allclose(r.as_numpy("posterior")[0], belief, rtol=1e-5, atol=1e-7, err_msg=f"step {t}")
    # Ended: the next step is refused, in Triton's words.
    with pytest.raises(InferenceServerException, match="must specify the START flag"):
        c.infer(MODEL, http_inputs(xs[0], binary), sequence_id=42)


def test_a_grpc_sequence_is_the_in_process_episode(cartpole):
    g = grpcclient.InferenceServerClient(url=cartpole.grpc)
    xs = states(10, seed=2)
    for t, (x, (action, belief)) in enumerate(zip(xs, expected(xs))):
        r = g.infer(MODEL, grpc_inputs(x), sequence_id="episode-7", sequence_start=t == 0)
        assert int(r.as_numpy("action")[0]) == action, f"step {t}"
        np.testing.assert_allclose(r.as_numpy("posterior")[0], belief, rtol=1e-5, atol=1e-7, err_msg=f"step {t}")
    g.infer(MODEL, grpc_inputs(xs[0]), sequence_id="episode-7", sequence_end=True)
    with pytest.raises(InferenceServerException, match="must specify the START flag"):
        g.infer(MODEL, grpc_inputs(xs[0]), sequence_id="episode-7")
    with pytest.raises(InferenceServerException, match="sequence 123456 to model"):
        g.infer(MODEL, grpc_inputs(xs[0]), sequence_id=123456)
    cfg = g.get_model_config(MODEL, as_json=True)["config"]
    assert "max_sequence_idle_microseconds" in cfg["sequence_batching"]


def test_interleaved_sequences_over_both_transports(cartpole):
    h = httpclient.InferenceServerClient(url=cartpole.http)
    g = grpcclient.InferenceServerClient(url=cartpole.grpc)
    a, b = states(6, seed=3), states(6, seed=4)
    want_a, want_b = expected(a), expected(b)
    for t in range(6):
        # a over HTTP, b over gRPC, step by step in turn.
        ra = h.infer(MODEL, http_inputs(a[t], True), sequence_id=1001, sequence_start=t == 0)
        rb = g.infer(MODEL, grpc_inputs(b[t]), sequence_id=1002, sequence_start=t == 0)
        np.testing.assert_allclose(ra.as_numpy("posterior")[0], want_a[t][1], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(rb.as_numpy("posterior")[0], want_b[t][1], rtol=1e-5, atol=1e-7)
    cfg = h.get_model_config(MODEL)
    assert cfg["sequence_batching"]["max_sequence_idle_microseconds"] > 0
    assert "sequence" in h.get_server_metadata()["extensions"]


def test_extra_request_fields_are_ignored(cartpole):
    body = {
        "model_name": MODEL,
        "model_version": "1",
        "inputs": [
            {"name": "state", "shape": [1, 4], "datatype": "FP32", "data": [0.0, 0.1, 0.0, -0.1]},
            {"name": "policy", "shape": [1], "datatype": "BYTES", "data": [POLICY]},
        ],
        "parameters": {"priority": 0, "custom": "x"},
    }
    req = urllib.request.Request(
        f"http://{cartpole.http}/v2/models/{MODEL}/infer",
        data=json.dumps(body).encode(),
        headers={"Content-Type": "application/json"},
    )
    with urllib.request.urlopen(req, timeout=10) as r:
        out = json.loads(r.read())
    assert {o["name"] for o in out["outputs"]} >= {"action", "posterior"}
    body["inputs"][0]["shape"] = "four"
    req = urllib.request.Request(f"http://{cartpole.http}/v2/models/{MODEL}/infer", data=json.dumps(body).encode())
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(req, timeout=10)
    assert e.value.code == 400 and "inputs[0].shape" in json.loads(e.value.read())["error"]


def test_sequences_over_a_grpc_stream_are_the_in_process_episodes(cartpole):
    """tritonclient's streaming API (ModelStreamInfer): two sequences
    interleaved on one stream, answered in order; an error (a step after
    the end) arrives as that request's error and the stream stays open."""
    import queue

    g = grpcclient.InferenceServerClient(url=cartpole.grpc)
    answers = queue.Queue()
    g.start_stream(callback=lambda result, error: answers.put((result, error)))
    a, b = states(7, seed=5), states(7, seed=6)
    want = {77: expected(a), "seventy-eight": expected(b)}
    got = {77: [], "seventy-eight": []}
    try:
        for t in range(7):
            for sid, xs in ((77, a), ("seventy-eight", b)):
                g.async_stream_infer(
                    MODEL,
                    grpc_inputs(xs[t]),
                    request_id=f"{sid}-{t}",
                    sequence_id=sid,
                    sequence_start=t == 0,
                    sequence_end=t == 6,
                )
        for _ in range(14):
            result, error = answers.get(timeout=60)
            assert error is None, error
            rid = result.get_response().id
            sid = 77 if rid.startswith("77-") else "seventy-eight"
            got[sid].append((int(rid.rsplit("-", 1)[1]), result))
        g.async_stream_infer(MODEL, grpc_inputs(a[0]), request_id="late", sequence_id=77)
        result, error = answers.get(timeout=60)
        assert error is not None and "must specify the START flag" in str(error)
        # Still open: a new sequence on the same stream works.
        g.async_stream_infer(MODEL, grpc_inputs(a[0]), sequence_id=79, sequence_start=True, sequence_end=True)
        result, error = answers.get(timeout=60)
        assert error is None and result.as_numpy("action").shape == (1,)
    finally:
        g.stop_stream()
    for sid in got:
        steps = [t for t, _ in got[sid]]
        assert steps == list(range(7)), f"{sid}: answers in order {steps}"
        for (t, r), (action, belief) in zip(got[sid], want[sid]):
            assert int(r.as_numpy("action")[0]) == action, f"{sid} step {t}"
            np.testing.assert_allclose(r.as_numpy("posterior")[0], belief, rtol=1e-5, atol=1e-7)
