"""Starts the real `legible serve` binary (HTTP and gRPC on free loopback
ports) for the KServe SDK tests, and stops it with SIGTERM afterwards."""

import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from served import CARTPOLE, Served  # noqa: E402


@pytest.fixture(scope="module")
def cartpole():
    s = Served(["--policies", str(CARTPOLE), "--grpc-addr", "127.0.0.1:0"])
    yield s
    s.stop()
