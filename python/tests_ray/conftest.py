"""Shared fixtures of the Ray tests: one local Ray for the session, the
real `legible serve` binary to compare with, HTTP on loopback.

Run inside a network namespace of their own (scripts/test-ray does:
`unshare -n`, then `ip link set lo up`), as Ray binds the machine's
interface, not loopback."""

import os
import pathlib
import re
import shutil
import subprocess
import time

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
MODELS = ROOT / "models"
TARGETS = MODELS / "cartpole-targets"
SET = TARGETS / "set.toml"
SERVE_PORT = 8000


def legible_binary():
    """The `legible` CLI: $LEGIBLE_BIN, else target/release/legible, else PATH."""
    for c in (os.environ.get("LEGIBLE_BIN"), str(ROOT / "target" / "release" / "legible"), shutil.which("legible")):
        if c and os.path.isfile(c) and os.access(c, os.X_OK):
            return c
    return None


@pytest.fixture(scope="session")
def states():
    return np.load(TARGETS / "states.npy")


@pytest.fixture(scope="session")
def local_ray():
    """Ray on this machine with 2 CPUs (a fresh one if another test left a
    different cluster)."""
    import ray

    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray


@pytest.fixture(scope="session")
def legible_server():
    """`legible serve` on a free loopback port: its base URL."""
    path = legible_binary()
    if path is None:
        pytest.fail("the legible CLI is needed: run `cargo build --release --bin legible` or set LEGIBLE_BIN")
    p = subprocess.Popen(
        [path, "serve", "--policies", str(SET), "--addr", "127.0.0.1:0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.time() + 30
        url = None
        while time.time() < deadline and url is None:
            line = p.stdout.readline()
            if not line and p.poll() is not None:
                break
            found = re.search(r"listening on (http://\S+)", line)
            if found:
                url = found.group(1)
        if url is None:
            pytest.fail("legible serve did not start")
        yield url
    finally:
        p.terminate()
        p.wait(timeout=30)


def post(session, url, body, **kw):
    """POST `body` (bytes or a JSON value) and return (status, parsed JSON)."""
    if isinstance(body, (bytes, str)):
        r = session.post(url, data=body, headers={"content-type": "application/json"}, timeout=60, **kw)
    else:
        r = session.post(url, json=body, timeout=60, **kw)
    return r.status_code, r.json(), r.headers
