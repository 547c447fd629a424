"""Loading sets and models: what loads, what it reports, and the errors."""

import numpy as np
import pytest

import legible
from conftest import CARTPOLE3, MODELS, TARGETS


def test_set_file_properties():
    s = legible.PolicySet.load(TARGETS / "set.toml")
    assert s.name == "cartpole-targets"
    assert s.names == ["far-left", "left", "right", "far-right"]
    assert s.num_policies == 4 and len(s) == 4
    assert s.num_actions == 2
    assert s.state_shape == (4,)
    assert s.state_dtype == "float32"
    assert s.alpha == 1.0
    assert s.observer == {"kind": "boltzmann", "tau": 1.0}
    assert "cartpole-targets" in repr(s)


def test_model_files_make_a_set():
    s = legible.PolicySet.load(CARTPOLE3)
    assert s.names == ["far-left", "left", "right"]
    one = legible.PolicySet.load(str(CARTPOLE3[0]))
    assert one.names == ["far-left"]


def test_model_files_match_the_set_file():
    states = np.load(TARGETS / "states.npy")
    from_files = legible.PolicySet.load(CARTPOLE3).q_values(states)
    from_toml = legible.PolicySet.load(TARGETS / "set.toml").q_values(states)
    np.testing.assert_array_equal(from_files, from_toml[:3])


def test_tabular_and_shared_sets_load():
    g = legible.PolicySet.load(MODELS / "gridworld" / "set.toml")
    assert (g.state_shape, g.state_dtype, g.num_actions) == ((), "int64", 4)
    t = legible.PolicySet.load(MODELS / "tunnel" / "set.toml")
    assert (t.state_shape, t.state_dtype, t.num_policies) == ((6, 12, 20), "int64", 4)


def test_missing_file_is_file_not_found(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(FileNotFoundError) as e:
        legible.PolicySet.load(missing)
    assert isinstance(e.value, legible.LegibleError)
    assert str(missing) in str(e.value)
    with pytest.raises(FileNotFoundError):
        legible.PolicySet.load([tmp_path / "a.onnx"])
    with pytest.raises(FileNotFoundError):
        legible.Model.load(tmp_path / "a.onnx")


def test_corrupt_model_is_value_error(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07 this is not a protobuf \xff\xff\xff")
    with pytest.raises(ValueError) as e:
        legible.PolicySet.load([bad])
    assert isinstance(e.value, legible.LegibleError)
    assert "bad.onnx" in str(e.value)
    with pytest.raises(legible.LegibleValueError):
        legible.Model.load(bad)


def test_invalid_set_file_names_the_problem(tmp_path):
    f = tmp_path / "set.toml"
    f.write_text('[[policy]]\nname = "a"\nmodel = "a.onnx"\nbogus = 1\n')
    with pytest.raises(ValueError, match="bogus"):
        legible.PolicySet.load(f)


def test_set_file_among_model_files_is_refused():
    with pytest.raises(ValueError, match="set file"):
        legible.PolicySet.load([CARTPOLE3[0], TARGETS / "set.toml"])


def test_bad_path_types():
    with pytest.raises(TypeError):
        legible.PolicySet.load(3)
    with pytest.raises(ValueError):
        legible.PolicySet.load([])


def test_same_message_as_the_cli(cli, tmp_path):
    import subprocess

    missing = tmp_path / "nope.toml"
    states = TARGETS / "states.npy"
    r = subprocess.run(
        [cli, "act", "--policies", str(missing), "--policy", "a", "--input", str(states)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2
    cli_message = r.stderr.strip().removeprefix("error: ")
    with pytest.raises(FileNotFoundError) as e:
        legible.PolicySet.load(missing)
    assert str(e.value) == cli_message


def test_sb3_and_cleanrl_checkpoints_load_as_they_are():
    # Real SB3 / CleanRL files (scripts/make_checkpoint_fixtures.py),
    # architectures inferred; Q-values as the libraries computed them.
    d = MODELS.parent / "tests" / "fixtures" / "checkpoints"
    s = legible.PolicySet.load([d / "sb3_dqn_cartpole.zip", d / "cleanrl_dqn_cartpole.cleanrl_model"])
    assert s.names == ["sb3_dqn_cartpole", "cleanrl_dqn_cartpole"]
    states = np.load(d / "sb3_dqn_cartpole.states.npy")
    q = s.q_values(states)
    assert np.abs(q[0] - np.load(d / "sb3_dqn_cartpole.q.npy")).max() < 1e-5


def test_channel_last_frames_give_sb3s_q_values():
    # Frames [N, H, W, C] as the image env gives them: the set transposes
    # them, as SB3's predict does (q_hwc.npy is SB3's own).
    d = MODELS.parent / "tests" / "fixtures" / "checkpoints"
    s = legible.PolicySet.load([d / "sb3_qrdqn_cnn.zip"])
    assert s.state_shape == (3, 36, 36)
    hwc = np.load(d / "sb3_qrdqn_cnn.states_hwc.npy").astype(np.float32)
    want = np.load(d / "sb3_qrdqn_cnn.q_hwc.npy")
    assert np.abs(s.q_values(hwc)[0] - want).max() < 1e-5
    # One frame without the batch axis, channel-last too.
    assert np.abs(s.q_values(hwc[0])[0] - want[0]).max() < 1e-5
