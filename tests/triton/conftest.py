"""Starts the real `legible serve` binary on a free loopback port for the
tritonclient tests, and stops it with SIGTERM afterwards."""

import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from served import CARTPOLE, GRID, ROOT, Served, legible_binary  # noqa: E402,F401


@pytest.fixture(scope="module")
def cartpole():
    s = Served(["--policies", str(CARTPOLE), "--grpc-addr", "127.0.0.1:0"])
    yield s
    s.stop()


@pytest.fixture(scope="module")
def grid():
    s = Served(["--policies", str(GRID)])
    yield s
    s.stop()
