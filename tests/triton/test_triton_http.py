"""tritonclient's HTTP client, in its default binary mode, against
`legible serve`: metadata, config, statistics, versions, the repository
index, and inference with binary inputs and outputs (checked against the
same request in JSON and against /v1/act)."""

import json
import urllib.request

import numpy as np
import pytest
import tritonclient.http as httpclient
from tritonclient.utils import InferenceServerException

POLICIES = ["far-left", "left", "right", "far-right"]
STATES = np.array([[0.01, -0.02, 0.03, 0.04], [0.1, 0.5, -0.05, -0.4], [-0.3, 0.0, 0.02, 0.1]], dtype=np.float32)


def client(served):
    return httpclient.InferenceServerClient(url=served.http)


def inputs(states, policies, binary=True, alpha=None):
    s = httpclient.InferInput("state", list(states.shape), "FP32")
    s.set_data_from_numpy(states, binary_data=binary)
    p = httpclient.InferInput("policy", [len(policies)], "BYTES")
    p.set_data_from_numpy(np.array(policies, dtype=np.object_), binary_data=binary)
    out = [s, p]
    if alpha is not None:
        a = httpclient.InferInput("alpha", [1], "FP64")
        a.set_data_from_numpy(np.array([alpha], dtype=np.float64), binary_data=binary)
        out.append(a)
    return out


def act(served, state, policy):
    body = json.dumps({"state": [float(x) for x in state], "policy": policy}).encode()
    req = urllib.request.Request(f"http://{served.http}/v1/act", data=body, headers={"content-type": "application/json"})
    with urllib.request.urlopen(req) as r:
        return json.load(r)


def test_health_and_server_metadata(cartpole):
    c = client(cartpole)
    assert c.is_server_live() and c.is_server_ready()
    assert c.is_model_ready("cartpole-targets")
    assert c.is_model_ready("cartpole-targets", "1")
    assert not c.is_model_ready("cartpole-targets", "2")
    meta = c.get_server_metadata()
    assert meta["name"] == "legible"
    assert "binary_tensor_data" in meta["extensions"]


def test_model_metadata_and_config(cartpole):
    c = client(cartpole)
    for version in ["", "1"]:
        m = c.get_model_metadata("cartpole-targets", version)
        assert m["name"] == "cartpole-targets" and m["versions"] == ["1"]
        assert m["inputs"][0] == {"name": "state", "datatype": "FP32", "shape": [-1, 4]}
        assert m["outputs"][0]["shape"] == [-1, 4, 2]
    cfg = c.get_model_config("cartpole-targets")
    assert cfg == c.get_model_config("cartpole-targets", "1")
    assert cfg["name"] == "cartpole-targets" and cfg["max_batch_size"] == 64
    state = cfg["input"][0]
    assert (state["name"], state["data_type"], state["dims"]) == ("state", "TYPE_FP32", [4])
    outs = {o["name"]: o for o in cfg["output"]}
    assert outs["q_values"]["dims"] == [4, 2] and outs["action"]["data_type"] == "TYPE_INT64"
    assert "max_queue_delay_microseconds" in cfg["dynamic_batching"]
    with pytest.raises(InferenceServerException, match="unknown version '7'"):
        c.get_model_config("cartpole-targets", "7")
    with pytest.raises(InferenceServerException, match="unknown model 'nope'"):
        c.get_model_metadata("nope")


def test_binary_infer_matches_json_and_v1_act(cartpole):
    c = client(cartpole)
    policies = ["left", "far-right", "right"]
    binary = c.infer("cartpole-targets", inputs(STATES, policies), request_id="r1")
    resp = binary.get_response()
    assert resp["id"] == "r1" and resp["model_version"] == "1"
    assert all("binary_data_size" in o["parameters"] for o in resp["outputs"]), resp
    as_json = c.infer(
        "cartpole-targets",
        inputs(STATES, policies, binary=False),
        outputs=[httpclient.InferRequestedOutput(n, binary_data=False) for n in ["q_values", "action", "posterior"]],
    )
    assert all("data" in o for o in as_json.get_response()["outputs"])
    q = binary.as_numpy("q_values")
    assert q.shape == (3, 4, 2) and q.dtype == np.float32
    np.testing.assert_allclose(q, as_json.as_numpy("q_values"), rtol=1e-6)
    np.testing.assert_array_equal(binary.as_numpy("action"), as_json.as_numpy("action"))
    np.testing.assert_allclose(binary.as_numpy("posterior"), as_json.as_numpy("posterior"), rtol=1e-6)
    assert binary.as_numpy("action").dtype == np.int64
    for row, policy in enumerate(policies):
        a = act(cartpole, STATES[row], policy)
        assert a["action"] == binary.as_numpy("action")[row]
        assert a["greedy_action"] == binary.as_numpy("greedy_action")[row]
        np.testing.assert_allclose(a["posterior"], binary.as_numpy("posterior")[row], rtol=1e-5)
        assert a["legibility"] == pytest.approx(float(binary.as_numpy("legibility")[row]), rel=1e-5)


def test_mixed_json_and_binary_tensors_in_one_request(cartpole):
    c = client(cartpole)
    s = httpclient.InferInput("state", [1, 4], "FP32")
    s.set_data_from_numpy(STATES[:1], binary_data=True)
    p = httpclient.InferInput("policy", [1], "BYTES")
    p.set_data_from_numpy(np.array(["far-left"], dtype=np.object_), binary_data=False)
    a = httpclient.InferInput("alpha", [1], "FP64")
    a.set_data_from_numpy(np.array([2.0]), binary_data=True)
    outs = [httpclient.InferRequestedOutput("action", binary_data=True),
            httpclient.InferRequestedOutput("legibility", binary_data=False)]
    r = c.infer("cartpole-targets", [s, p, a], outputs=outs, model_version="1")
    kinds = {o["name"]: ("data" in o) for o in r.get_response()["outputs"]}
    assert kinds == {"action": False, "legibility": True}
    assert r.as_numpy("action").shape == (1,)
    assert 0.0 < float(r.as_numpy("legibility")[0]) <= 1.0
    reference = c.infer("cartpole-targets", inputs(STATES[:1], ["far-left"], alpha=2.0))
    assert r.as_numpy("action")[0] == reference.as_numpy("action")[0]


def test_integer_states_and_policy_indices_in_binary(grid):
    c = httpclient.InferenceServerClient(url=grid.http)
    s = httpclient.InferInput("state", [2], "INT64")
    s.set_data_from_numpy(np.array([0, 1], dtype=np.int64))
    p = httpclient.InferInput("policy", [2], "INT32")
    p.set_data_from_numpy(np.array([0, 1], dtype=np.int32))
    r = c.infer("grid", [s, p])
    # The README's example: state 0 pursuing left, state 1 pursuing right.
    assert list(r.as_numpy("action")) == [1, 2]
    assert list(r.as_numpy("greedy_action")) == [0, 2]


def test_bad_binary_input_is_a_400_naming_it(cartpole):
    c = client(cartpole)
    s = httpclient.InferInput("state", [1, 4], "FP32")
    s.set_data_from_numpy(np.array([[np.nan, 0, 0, 0]], dtype=np.float32))
    with pytest.raises(InferenceServerException, match=r"input 'state'\.data\[0\]: not a finite number"):
        c.infer("cartpole-targets", [s, inputs(STATES[:1], ["left"])[1]])
    wrong = httpclient.InferInput("state", [1, 3], "FP32")
    wrong.set_data_from_numpy(np.zeros((1, 3), dtype=np.float32))
    with pytest.raises(InferenceServerException, match=r"shape \[1, 3\]"):
        c.infer("cartpole-targets", [wrong, inputs(STATES[:1], ["left"])[1]])
    # The server still answers.
    assert c.infer("cartpole-targets", inputs(STATES[:1], ["left"])).as_numpy("action").shape == (1,)


def test_statistics_and_repository_index(cartpole):
    c = client(cartpole)
    before = c.get_inference_statistics("cartpole-targets")["model_stats"][0]
    c.infer("cartpole-targets", inputs(STATES, ["left"] * 3))
    after = c.get_inference_statistics("cartpole-targets", "1")["model_stats"][0]
    assert after["name"] == "cartpole-targets" and after["version"] == "1"
    assert after["inference_count"] == before["inference_count"] + 3
    assert after["inference_stats"]["success"]["count"] == before["inference_stats"]["success"]["count"] + 1
    assert after["inference_stats"]["queue"]["ns"] >= before["inference_stats"]["queue"]["ns"]
    assert any(b["batch_size"] == 3 for b in after["batch_stats"])
    every = c.get_inference_statistics()
    assert [m["name"] for m in every["model_stats"]] == ["cartpole-targets"]
    index = c.get_model_repository_index()
    assert index == [{"name": "cartpole-targets", "version": "1", "state": "READY"}]
