#!/usr/bin/env python3
"""Per-step latency of legible from Python, beside the ways a Python user
would otherwise get a legible action, in one run (a benchmark, not a test).

    python scripts/bench_python.py [--steps 10000] [--out docs/bench/python.md]

What it times, one state per step (B = 1), median and p99 over --steps calls
after a warm-up, each engine in turn and then again in reverse order
(the table shows the median of both passes):

- ``legible act``: ``PolicySet.act(state, policy)`` in-process;
- ``legible Episode.step``: the sequential observer;
- ``legible Agent.predict``: SB3's call on a legible agent;
- ``onnxruntime + numpy``: C InferenceSessions and the legibility head in
  numpy (Boltzmann observer, the posterior and the argmax of Q_leg);
- ``SB3 DQN.predict``: stable-baselines3's own predict on a DQN of the
  same size (only where SB3 is installed: latency, not the same weights);
- ``legible serve`` over HTTP: ``POST /v1/act`` with a keep-alive
  connection (``--max-queue-delay-us 0``), only with --serve BINARY.

Sets: the C = 3 CartPole set (three of models/cartpole-targets) and the
tunnel set (models/tunnel, C = 4). Then batch throughput: ``q_values`` at
B = 256 and B = 4096 from Python against ``legible bench --policies`` (Rust)
on the same set, and the same call on a copy made each time, which is what
reading the input in place saves.
"""

import argparse
import json
import os
import pathlib
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
TARGETS = ROOT / "models" / "cartpole-targets"
CARTPOLE3 = [TARGETS / "far-left.onnx", TARGETS / "left.onnx", TARGETS / "right.onnx"]
TUNNEL = ROOT / "models" / "tunnel"


def timed(fn, states, steps, warmup=500):
    n = len(states)
    for i in range(warmup):
        fn(states[i % n])
    out = np.empty(steps)
    clock = time.perf_counter_ns
    for i in range(steps):
        s = states[i % n]
        t0 = clock()
        fn(s)
        out[i] = clock() - t0
    return out / 1000.0  # microseconds


def onnxruntime_step(paths, tau=1.0, alpha=1.0, pursued=1, threads=1):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    sessions = [ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"]) for p in paths]
    names = [s.get_inputs()[0].name for s in sessions]

    def step(state):
        x = state[None]
        q = np.stack([s.run(None, {n: x})[0][0] for s, n in zip(sessions, names)])  # [C, A]
        z = q / tau
        z = z - z.max(axis=1, keepdims=True)
        log_pa = z - np.log(np.exp(z).sum(axis=1, keepdims=True))  # log P(a | pi)
        log_post = log_pa - np.logaddexp.reduce(log_pa, axis=0, keepdims=True)  # uniform prior
        q_leg = q[pursued] + alpha * log_post[pursued]
        return int(np.argmax(q_leg))

    return step


def sb3_step():
    try:
        import gymnasium as gym
        from stable_baselines3 import DQN
    except ImportError:
        return None
    model = DQN("MlpPolicy", gym.make("CartPole-v1"), policy_kwargs={"net_arch": [120, 84]}, device="cpu")
    return lambda s: model.predict(s, deterministic=True)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http_step(binary, set_file, policy):
    import http.client

    port = free_port()
    proc = subprocess.Popen(
        [binary, "serve", "--policies", str(set_file), "--addr", f"127.0.0.1:{port}", "--max-queue-delay-us", "0"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 30
    conn = None
    while time.time() < deadline:
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port)
            conn.request("GET", "/v2/health/ready")
            if conn.getresponse().read() is not None:
                break
        except OSError:
            time.sleep(0.1)
    headers = {"Content-Type": "application/json"}

    def step(state):
        body = json.dumps({"state": state.tolist(), "policy": policy})
        conn.request("POST", "/v1/act", body, headers)
        r = conn.getresponse()
        data = r.read()
        if r.status != 200:
            raise RuntimeError(data)
        return data

    return step, proc


def rust_bench(binary, set_file, batch):
    out = subprocess.run(
        [binary, "bench", "--policies", str(set_file), "--batch", str(batch), "--json", "--min-time-ms", "2000"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    for line in out.splitlines():
        row = json.loads(line)
        if row.get("batch") == batch and "median_us" in row and row.get("engine", "batched") != "sequential":
            return row["median_us"]
    raise RuntimeError(out)


def batch_timing(fn, x, seconds=2.0):
    fn(x)
    times = []
    end = time.time() + seconds
    while time.time() < end or len(times) < 20:
        t0 = time.perf_counter_ns()
        fn(x)
        times.append((time.perf_counter_ns() - t0) / 1000.0)
    return statistics.median(times)


def write_set(paths, directory):
    f = pathlib.Path(directory) / "cartpole3.toml"
    f.write_text("".join(f'[[policy]]\nname = "{p.stem}"\nmodel = "{p}"\n' for p in paths))
    return f


def main():
    import legible

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--serve", help="the legible binary, to time `legible serve` over HTTP and `legible bench`")
    ap.add_argument("--out", help="also write the tables (markdown) here")
    ap.add_argument("--png", help="also plot the per-step medians and p99 here (needs matplotlib)")
    args = ap.parse_args()

    tmp = tempfile.mkdtemp()
    set3 = write_set(CARTPOLE3, tmp)
    cart = legible.PolicySet.load(CARTPOLE3)
    cart_states = np.load(TARGETS / "states.npy")
    tunnel = legible.PolicySet.load(TUNNEL / "set.toml")
    tunnel_states = np.load(TUNNEL / "states.npy")

    cases = {
        "cartpole C=3": [
            ("legible act", lambda s: cart.act(s, "left").actions),
            ("legible Episode.step", (lambda ep: lambda s: ep.step(s).actions)(cart.episode("left"))),
            ("legible Agent.predict", (lambda ag: lambda s: ag.predict(s, deterministic=True))(cart.agent("left"))),
            ("onnxruntime + numpy", onnxruntime_step(CARTPOLE3, pursued=1)),
        ],
        "tunnel C=4": [
            ("legible act", lambda s: tunnel.act(s, "color0").actions),
            # The tunnel's ONNX twin takes one colour's view [3, W, S]: the
            # baseline runs it on the C views as one batch.
            ("onnxruntime + numpy", tunnel_ort_step(TUNNEL / "tunnel.onnx", [[2, 0, 1], [3, 0, 1], [4, 0, 1], [5, 0, 1]])),
        ],
    }
    sb3 = sb3_step()
    if sb3 is not None:
        cases["cartpole C=3"].append(("SB3 DQN.predict (one policy)", sb3))
    procs = []
    if args.serve:
        step, proc = http_step(args.serve, set3, "left")
        procs.append(proc)
        cases["cartpole C=3"].append(("legible serve, HTTP keep-alive", step))

    results = {}
    try:
        for order in (1, -1):
            for case, engines in cases.items():
                states = cart_states if case.startswith("cartpole") else tunnel_states
                for name, fn in engines[::order]:
                    us = timed(fn, states, args.steps)
                    results.setdefault((case, name), []).append((np.median(us), np.percentile(us, 99)))
    finally:
        for p in procs:
            p.terminate()

    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    lines = [
        f"legible {legible.__version__}, Python {platform.python_version()}, {cpu}, "
        f"{os.cpu_count()} CPUs, {args.steps} steps per pass, 2 passes (median of the passes)",
        "",
        "| set | engine | median us | p99 us | vs legible act |",
        "|---|---|---:|---:|---:|",
    ]
    for case, engines in cases.items():
        base = statistics.median(m for m, _ in results[(case, "legible act")])
        for name, _ in engines:
            med = statistics.median(m for m, _ in results[(case, name)])
            p99 = statistics.median(p for _, p in results[(case, name)])
            lines.append(f"| {case} | {name} | {med:.1f} | {p99:.1f} | {med / base:.1f}x |")

    # Batches: Python q_values vs Rust `legible bench`, and the cost of a copy.
    lines += ["", "| set | batch | Python q_values us | on a copy us | Rust bench us | Python / Rust |", "|---|---:|---:|---:|---:|---:|"]
    big = np.tile(cart_states, (64, 1))
    for batch in (256, 4096):
        x = np.ascontiguousarray(big[:batch])
        py_us = batch_timing(cart.q_values, x)
        copy_us = batch_timing(lambda a: cart.q_values(a.copy()), x)
        rust = rust_bench(args.serve, set3, batch) if args.serve else float("nan")
        lines.append(f"| cartpole C=3 | {batch} | {py_us:.1f} | {copy_us:.1f} | {rust:.1f} | {py_us / rust:.2f} |")

    text = "\n".join(lines)
    print(text)
    if args.out:
        pathlib.Path(args.out).write_text(text + "\n")
    if args.png:
        plot(cases, results, lines[0], args.png)


def plot(cases, results, subtitle, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(case, name) for case, engines in cases.items() for name, _ in engines]
    med = [statistics.median(m for m, _ in results[r]) for r in rows]
    p99 = [statistics.median(p for _, p in results[r]) for r in rows]
    fig, ax = plt.subplots(figsize=(9, 0.45 * len(rows) + 1.6))
    y = list(range(len(rows)))[::-1]
    colours = ["#2b6cb0" if name.startswith("legible") and "serve" not in name else "#a0aec0" for _, name in rows]
    ax.barh(y, med, color=colours, label="median")
    ax.scatter(p99, y, marker="|", s=200, color="black", label="p99")
    for yi, m in zip(y, med):
        ax.text(m * 1.08, yi, f"{m:.1f} us", va="center", fontsize=8)
    ax.set_yticks(y)
    ax.set_yticklabels([f"{case}: {name}" for case, name in rows], fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("microseconds per step (B = 1), log scale")
    ax.set_title("One legible action from Python\n" + subtitle.split(", 2 passes")[0], fontsize=9)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def tunnel_ort_step(path, views, tau=0.1, alpha=1.0, pursued=0):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name

    def step(state):
        x = np.stack([state[v] for v in views])  # the C views as one batch
        q = sess.run(None, {name: x})[0]  # [C, A]
        z = q / tau
        z = z - z.max(axis=1, keepdims=True)
        log_pa = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
        log_post = log_pa - np.logaddexp.reduce(log_pa, axis=0, keepdims=True)
        return int(np.argmax(q[pursued] + alpha * log_post[pursued]))

    return step


if __name__ == "__main__":
    sys.exit(main())
