"""legible.Model: a plain ONNX forward pass."""

import numpy as np
import pytest

import legible
from conftest import FIXTURES, MODELS


def test_model_describes_its_inputs_and_outputs():
    m = legible.Model.load(MODELS / "cartpole" / "cartpole.onnx")
    (inp,) = m.inputs
    assert inp["dtype"] == "float32" and inp["shape"].endswith("4]")
    (out,) = m.outputs
    assert out["dtype"] == "float32"
    assert "cartpole.onnx" in repr(m)


def test_fixture_networks_match_pytorch():
    # The parity fixtures: PyTorch's outputs for batch 5 (tests/onnx_parity.rs).
    for name in ["cartpole_mlp", "sb3_dqn", "dueling", "nature_cnn", "tunnel_embed"]:
        d = FIXTURES / "onnx" / name
        m = legible.Model.load(d / "legacy.onnx")
        x = np.load(d / "input_b5.npy")
        np.testing.assert_allclose(m.run(x), np.load(d / "expected_b5.npy"), atol=1e-4, err_msg=name)


def test_run_takes_a_dict_by_name():
    m = legible.Model.load(MODELS / "cartpole" / "cartpole.onnx")
    states = np.load(MODELS / "cartpole" / "states.npy")
    name = m.inputs[0]["name"]
    np.testing.assert_array_equal(m.run({name: states}), m.run(states))
    with pytest.raises(ValueError, match="no array for input"):
        m.run({"wrong": states})


def test_run_refuses_a_lossy_cast():
    m = legible.Model.load(MODELS / "cartpole" / "cartpole.onnx")
    with pytest.raises(TypeError, match="float32"):
        m.run(np.zeros((2, 4)))
    with pytest.raises(ValueError):
        m.run(np.zeros((2, 7), dtype=np.float32))
