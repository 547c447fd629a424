"""tritonclient against `legible serve --model-repository DIR`: a temporary
Triton-style repository (two versions of the CartPole target set, a plain
ONNX model, a set that fails to load), over HTTP and gRPC."""

import shutil

import numpy as np
import pytest
import tritonclient.grpc as grpcclient
import tritonclient.http as httpclient
from tritonclient.utils import InferenceServerException

from conftest import ROOT, Served

STATE = np.array([[0.01, -0.02, 0.03, 0.04]], dtype=np.float32)


@pytest.fixture(scope="module")
def repository(tmp_path_factory):
    root = tmp_path_factory.mktemp("repository")
    targets = ROOT / "models" / "cartpole-targets"
    for v in ("1", "2"):
        shutil.copytree(targets, root / "targets" / v)
    (root / "cartpole" / "1").mkdir(parents=True)
    shutil.copy(ROOT / "models" / "cartpole" / "cartpole.onnx", root / "cartpole" / "1" / "model.onnx")
    (root / "broken" / "1").mkdir(parents=True)
    (root / "broken" / "1" / "set.toml").write_text('[[policy]]\nname = "gone"\nmodel = "missing.onnx"\n')
    s = Served(["--model-repository", str(root), "--grpc-addr", "127.0.0.1:0"])
    yield s
    s.stop()


def infer(client, mod, model, policy, version=""):
    s = mod.InferInput("state", list(STATE.shape), "FP32")
    s.set_data_from_numpy(STATE)
    p = mod.InferInput("policy", [1], "BYTES")
    p.set_data_from_numpy(np.array([policy], dtype=np.object_))
    return client.infer(model, [s, p], model_version=version)


def test_every_model_and_version_over_http_and_grpc(repository):
    h = httpclient.InferenceServerClient(url=repository.http)
    g = grpcclient.InferenceServerClient(url=repository.grpc)
    index = {(m["name"], m.get("version", "")): m for m in h.get_model_repository_index()}
    assert {k: m["state"] for k, m in index.items()} == {
        ("broken", "1"): "UNAVAILABLE",
        ("cartpole", "1"): "READY",
        ("targets", "1"): "READY",
        ("targets", "2"): "READY",
    }
    assert "missing.onnx" in index[("broken", "1")]["reason"]
    grpc_index = g.get_model_repository_index(as_json=True)["models"]
    assert len(grpc_index) == 4
    assert h.is_server_ready() and g.is_server_ready()
    assert h.get_model_metadata("targets")["versions"] == ["1", "2"]
    for client, mod in ((h, httpclient), (g, grpcclient)):
        assert client.is_model_ready("targets", "1") and client.is_model_ready("cartpole")
        assert not client.is_model_ready("broken")
        for version, want in (("", "2"), ("1", "1"), ("2", "2")):
            r = infer(client, mod, "targets", "left", version)
            assert r.as_numpy("action").shape == (1,)
            resp = r.get_response(as_json=True) if mod is grpcclient else r.get_response()
            got = resp["model_version"]
            assert got == want
        one = infer(client, mod, "cartpole", "model")
        assert one.as_numpy("q_values").shape == (1, 1, 2)
        with pytest.raises(InferenceServerException, match="UNAVAILABLE"):
            infer(client, mod, "broken", "gone")
        with pytest.raises(InferenceServerException, match="unknown version '7'"):
            infer(client, mod, "targets", "left", "7")
