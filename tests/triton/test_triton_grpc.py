"""tritonclient's gRPC client against `legible serve --grpc-addr`:
health, metadata, config, statistics, the repository index, versions, and
inference (raw tensors both ways) agreeing with the HTTP answers."""

import numpy as np
import pytest
import tritonclient.grpc as grpcclient
import tritonclient.http as httpclient
from tritonclient.utils import InferenceServerException

STATES = np.array([[0.01, -0.02, 0.03, 0.04], [0.1, 0.5, -0.05, -0.4]], dtype=np.float32)
MODEL = "cartpole-targets"


def grpc_inputs(states, policies):
    s = grpcclient.InferInput("state", list(states.shape), "FP32")
    s.set_data_from_numpy(states)
    p = grpcclient.InferInput("policy", [len(policies)], "BYTES")
    p.set_data_from_numpy(np.array(policies, dtype=np.object_))
    return [s, p]


def test_health_metadata_config(cartpole):
    c = grpcclient.InferenceServerClient(url=cartpole.grpc)
    assert c.is_server_live() and c.is_server_ready()
    assert c.is_model_ready(MODEL) and c.is_model_ready(MODEL, "1")
    assert not c.is_model_ready(MODEL, "2") and not c.is_model_ready("nope")
    meta = c.get_server_metadata(as_json=True)
    assert meta["name"] == "legible" and "binary_tensor_data" in meta["extensions"]
    m = c.get_model_metadata(MODEL, as_json=True)
    assert m["versions"] == ["1"]
    assert m["inputs"][0] == {"name": "state", "datatype": "FP32", "shape": ["-1", "4"]}
    cfg = c.get_model_config(MODEL, "1", as_json=True)["config"]
    assert cfg["name"] == MODEL and cfg["max_batch_size"] == 64
    assert cfg["input"][0]["data_type"] == "TYPE_FP32" and cfg["input"][0]["dims"] == ["4"]
    assert cfg["output"][0]["dims"] == ["4", "2"]
    # The protobuf has one scheduling choice: the sequence batcher (its
    # "oldest" strategy batches across sequences and plain requests).
    assert "max_sequence_idle_microseconds" in cfg["sequence_batching"]
    with pytest.raises(InferenceServerException, match="unknown version '3'"):
        c.get_model_metadata(MODEL, "3")


def test_infer_agrees_with_http(cartpole):
    g = grpcclient.InferenceServerClient(url=cartpole.grpc)
    h = httpclient.InferenceServerClient(url=cartpole.http)
    policies = ["right", "far-left"]
    r = g.infer(MODEL, grpc_inputs(STATES, policies), request_id="g1")
    assert r.get_response().id == "g1" and r.get_response().model_version == "1"
    hs = httpclient.InferInput("state", [2, 4], "FP32")
    hs.set_data_from_numpy(STATES)
    hp = httpclient.InferInput("policy", [2], "BYTES")
    hp.set_data_from_numpy(np.array(policies, dtype=np.object_))
    want = h.infer(MODEL, [hs, hp])
    for name in ["q_values", "action", "greedy_action", "posterior", "legibility"]:
        got = r.as_numpy(name)
        assert got.dtype == want.as_numpy(name).dtype, name
        np.testing.assert_allclose(got, want.as_numpy(name), rtol=1e-6, err_msg=name)
    only = g.infer(MODEL, grpc_inputs(STATES[:1], ["left"]), outputs=[grpcclient.InferRequestedOutput("action")])
    assert [o.name for o in only.get_response().outputs] == ["action"]


def test_bad_input_is_invalid_argument_naming_it(cartpole):
    c = grpcclient.InferenceServerClient(url=cartpole.grpc)
    with pytest.raises(InferenceServerException, match="no policy 'up'") as e:
        c.infer(MODEL, grpc_inputs(STATES[:1], ["up"]))
    assert "INVALID_ARGUMENT" in str(e.value.status())
    with pytest.raises(InferenceServerException, match="unknown model"):
        c.infer("nope", grpc_inputs(STATES[:1], ["left"]))


def test_statistics_and_repository_index(cartpole):
    c = grpcclient.InferenceServerClient(url=cartpole.grpc)
    before = c.get_inference_statistics(MODEL, as_json=True)["model_stats"][0]
    c.infer(MODEL, grpc_inputs(STATES, ["left", "left"]))
    after = c.get_inference_statistics(MODEL, "1", as_json=True)["model_stats"][0]
    assert int(after["inference_count"]) == int(before.get("inference_count", 0)) + 2
    index = c.get_model_repository_index(as_json=True)
    assert index["models"] == [{"name": MODEL, "version": "1", "state": "READY"}]
