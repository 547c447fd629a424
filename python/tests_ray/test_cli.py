"""`serve run legible.ray:app policies=...` and `serve run
deploy/ray/serve_config.yaml` work as a user types them: on Serve's default
port, /v1/act and KServe answering as `legible serve` does.

Runs before the modules that start Ray in this process (each `serve run`
starts and stops a local Ray of its own)."""

import os
import signal
import subprocess
import sys
import time

import pytest
import requests

from conftest import ROOT, SERVE_PORT, post

SERVE = os.path.join(os.path.dirname(sys.executable), "serve")
BASE = f"http://127.0.0.1:{SERVE_PORT}"


def serve_run(*args, timeout=120):
    """`serve run ARGS` from the repository root, until its app is ready."""
    p = subprocess.Popen(
        [SERVE, "run", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        env=dict(os.environ, RAY_USAGE_STATS_ENABLED="0"),
    )
    deadline = time.time() + timeout
    while time.time() < deadline:
        if p.poll() is not None:
            pytest.fail(f"serve run {' '.join(args)} exited: {p.stdout.read().decode()[-3000:]}")
        try:
            if requests.get(BASE + "/v2/health/ready", timeout=2).status_code == 200:
                return p
        except requests.RequestException:
            pass
        time.sleep(0.5)
    stop(p)
    pytest.fail(f"serve run {' '.join(args)} did not get ready in {timeout} s")


def stop(p):
    """Ctrl-C, as a user would (serve run then shuts its Ray down)."""
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGINT)
        try:
            p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    # Serve's port is free again before the next module starts its own.
    deadline = time.time() + 30
    while time.time() < deadline:
        try:
            requests.get(BASE + "/", timeout=1)
        except requests.RequestException:
            return
        time.sleep(0.5)


def compare(legible_server, states):
    with requests.Session() as http:
        for body in (
            {"state": states[0].tolist(), "policy": "left"},
            {"states": states[1:4].tolist(), "policy": "far-right", "alpha": 2.0, "episode_state": [{}, None, {}]},
        ):
            a = post(http, legible_server + "/v1/act", body)
            b = post(http, BASE + "/v1/act", body)
            assert a[0] == b[0] == 200 and a[1] == b[1]
        st = {"name": "state", "shape": [2, 4], "datatype": "FP32", "data": states[:2].ravel().tolist()}
        a = post(http, legible_server + "/v2/models/cartpole-targets/infer", {"inputs": [st]})
        b = post(http, BASE + "/v2/models/cartpole-targets/infer", {"inputs": [st]})
        assert a[0] == b[0] == 200 and a[1] == b[1]


def test_serve_run_import_path(legible_server, states):
    p = serve_run("legible.ray:app", "policies=models/cartpole-targets/set.toml", "num_cpus=0.5")
    try:
        compare(legible_server, states)
    finally:
        stop(p)


def test_serve_run_config_file(legible_server, states):
    p = serve_run("deploy/ray/serve_config.yaml")
    try:
        compare(legible_server, states)
    finally:
        stop(p)
