"""Non-finite states are refused unless the caller opts in (issue 21)."""

import pathlib

import numpy as np
import pytest

import legible

SETS = pathlib.Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "sets"


def test_nan_states_raise_unless_allowed():
    s = legible.PolicySet.load(str(SETS / "cartpole.toml"))
    x = np.zeros((2, 4), dtype=np.float32)
    x[1, 2] = np.nan
    with pytest.raises(ValueError, match="element 6 is NaN"):
        s.act(x, 0)
    with pytest.raises(ValueError, match="not a finite number"):
        s.q_values(x)
    # Opted in, the state reaches the network (what its Q-values are is
    # the kernels' business).
    assert s.q_values(x, allow_non_finite=True).shape == (2, 2, 2)
    x[1, 2] = np.inf
    with pytest.raises(ValueError, match="inf"):
        s.act(x, 0)
