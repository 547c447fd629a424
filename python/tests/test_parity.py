"""The Python results equal `legible act --json` on the shipped sets."""

import json
import subprocess

import numpy as np
import pytest

import legible
from conftest import FIXTURES, MODELS, TARGETS

SETS = [
    (TARGETS / "set.toml", "left", None),
    (TARGETS / "set.toml", "far-right", 3.0),
    (MODELS / "gridworld" / "set.toml", "g1", None),
    (MODELS / "tunnel" / "set.toml", "color0", None),
    (MODELS / "tunnel" / "set.toml", "color2", 0.5),
]


@pytest.mark.parametrize("set_file,policy,alpha", SETS, ids=lambda v: str(v).split("/")[-2:] if "/" in str(v) else str(v))
def test_act_matches_the_cli(cli, set_file, policy, alpha):
    states_file = set_file.parent / "states.npy"
    cmd = [cli, "act", "--policies", str(set_file), "--policy", policy, "--input", str(states_file), "--json"]
    if alpha is not None:
        cmd += ["--alpha", str(alpha)]
    r = subprocess.run(cmd, capture_output=True, text=True, check=True)
    rows = [json.loads(line) for line in r.stdout.splitlines() if line.strip()]
    states = np.load(states_file)
    out = legible.PolicySet.load(set_file).act(states, policy, alpha=alpha)
    assert len(rows) == len(states)
    np.testing.assert_array_equal(out.actions, [row["legible_action"] for row in rows])
    np.testing.assert_array_equal(out.greedy_actions, [row["greedy_action"] for row in rows])
    # Same engine, same arithmetic: equal to the printed precision.
    np.testing.assert_allclose(out.posterior, [row["posterior_legible"] for row in rows], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(out.posterior_greedy, [row["posterior_greedy"] for row in rows], rtol=1e-6, atol=1e-7)


def test_model_run_matches_qvalues_on_disk():
    # models/cartpole/qvalues.npy is `legible qvalues` on states.npy.
    m = legible.Model.load(MODELS / "cartpole" / "cartpole.onnx")
    states = np.load(MODELS / "cartpole" / "states.npy")
    np.testing.assert_allclose(m.run(states), np.load(MODELS / "cartpole" / "qvalues.npy"), rtol=1e-6)


def test_model_run_matches_the_cli(cli, tmp_path):
    fixture = FIXTURES / "onnx" / "nature_cnn"
    model, states_file = fixture / "legacy.onnx", fixture / "input_b5.npy"
    out = tmp_path / "q.npy"
    subprocess.run([cli, "qvalues", str(model), "--input", str(states_file), "--output", str(out)], check=True, capture_output=True)
    q = legible.Model.load(model).run(np.load(states_file))
    np.testing.assert_array_equal(q, np.load(out))
