"""The real `legible serve` binary on a free loopback port, for the Python
client suites (tests/triton with tritonclient, tests/kserve with the KServe
SDK: their generated protobuf modules cannot share one process)."""

import os
import pathlib
import signal
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
CARTPOLE = ROOT / "models" / "cartpole-targets" / "set.toml"
GRID = ROOT / "tests" / "fixtures" / "sets" / "grid.toml"


def legible_binary():
    path = os.environ.get("LEGIBLE_BIN") or str(ROOT / "target" / "release" / "legible")
    if not (os.path.isfile(path) and os.access(path, os.X_OK)):
        pytest.fail(f"no legible binary at {path}: run `cargo build --release --bin legible` or set LEGIBLE_BIN")
    return path


class Served:
    """A running `legible serve`: its HTTP address (host:port), its gRPC
    address when asked for, and the process (stopped with SIGTERM)."""

    def __init__(self, args):
        self.proc = subprocess.Popen(
            [legible_binary(), "serve", "--addr", "127.0.0.1:0", *args],
            stderr=subprocess.PIPE,
            text=True,
        )
        banner = self.proc.stderr.readline()
        if "listening on http://" not in banner:
            self.proc.kill()
            raise RuntimeError(f"legible serve did not start: {banner}{self.proc.stderr.read()}")
        self.http = banner.split("listening on http://")[1].split()[0].rstrip(",")
        self.grpc = banner.split("grpc on ")[1].split()[0].rstrip(",") if "grpc on " in banner else None

    def stop(self):
        self.proc.send_signal(signal.SIGTERM)
        try:
            assert self.proc.wait(timeout=60) == 0
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
