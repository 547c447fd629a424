"""Shared paths and the CLI binary the parity tests compare against."""

import os
import pathlib
import shutil

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
MODELS = ROOT / "models"
FIXTURES = ROOT / "tests" / "fixtures"
TARGETS = MODELS / "cartpole-targets"
# A C = 3 CartPole set, as the benchmark uses: three ONNX files.
CARTPOLE3 = [TARGETS / "far-left.onnx", TARGETS / "left.onnx", TARGETS / "right.onnx"]


def legible_binary():
    """The `legible` CLI: $LEGIBLE_BIN, else target/release/legible, else PATH."""
    candidates = [os.environ.get("LEGIBLE_BIN"), str(ROOT / "target" / "release" / "legible"), shutil.which("legible")]
    for c in candidates:
        if c and os.path.isfile(c) and os.access(c, os.X_OK):
            return c
    return None


@pytest.fixture(scope="session")
def cli():
    path = legible_binary()
    if path is None:
        pytest.fail(
            "the legible CLI is needed for the parity tests: run `cargo build --release` "
            "or set LEGIBLE_BIN (.ci/run builds it before pytest)"
        )
    return path
