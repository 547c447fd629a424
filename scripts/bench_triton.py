#!/usr/bin/env python3
"""`legible serve` against Triton Inference Server, side by side, in one run.

Triton is the tritonserver that the `nvidia-pytriton` package ships (PyPI),
serving a Python model that runs the set's four ONNX MLPs
(models/cartpole-targets/set.toml) through onnxruntime sessions and a numpy
legibility head (Boltzmann observer, the set's tau and alpha), giving the
same outputs as legible: q_values [B, C, A], action, greedy_action,
posterior [B, C], legibility. Both servers are measured interleaved
(round-robin rounds) with the same tritonclient clients:

- a lone client's infer and is_server_ready round trips, HTTP (binary
  mode, keep-alive) and gRPC, medians;
- closed-loop HTTP throughput of N clients (default 16) over 4 processes.

The one request difference: Triton's batching model takes `policy` as
[B, 1] (every input of a model with max_batch_size has a batch dimension
first), legible as [B]; the state is [1, 4] for both. Likewise Triton
answers action, greedy_action and legibility as [B, 1], legible as [B].

Setup (pytriton's Python backend loads only in a venv made from Debian's
own Python 3.11, /usr/bin/python3.11, not a pyenv build; keep it out of
the repository):

    /usr/bin/python3.11 -m venv /work/venv-pytriton
    /work/venv-pytriton/bin/pip install nvidia-pytriton onnxruntime 'tritonclient[http,grpc]' numpy
    cargo build --release --bin legible
    /work/venv-pytriton/bin/python scripts/bench_triton.py --binary target/release/legible

The Triton side runs in a child process of this script (`--serve-triton`).
"""

import argparse
import multiprocessing as mp
import os
import pathlib
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
SET_DIR = ROOT / "models" / "cartpole-targets"
SET = SET_DIR / "set.toml"
MODEL = "cartpole-targets"
POLICIES = ["far-left", "left", "right", "far-right"]  # set.toml's order
TAU, ALPHA = 1.0, 1.0  # set.toml's [observer] tau and [legibility] alpha
STATE = np.array([[0.01, -0.02, 0.03, 0.04]], dtype=np.float32)


def head(q, pursued):
    """The legibility head in numpy, f64 inside as legible's is: q [B, C, A]
    and pursued [B] -> action, greedy, posterior [B, C] (for the returned
    action), legibility [B]. Uniform prior, Boltzmann observer."""
    q = q.astype(np.float64)
    z = q / TAU
    logp = z - z.max(axis=2, keepdims=True)
    logp -= np.log(np.exp(logp).sum(axis=2, keepdims=True))  # log P(a | pi, s)
    m = logp.max(axis=1, keepdims=True)
    lpost = logp - (m + np.log(np.exp(logp - m).sum(axis=1, keepdims=True)))  # log P(pi | s, a)
    rows = np.arange(q.shape[0])
    qr = q[rows, pursued]  # [B, A]
    leg = qr + ALPHA * lpost[rows, pursued]
    action = leg.argmax(axis=1)  # ties to the lowest index, as legible's
    greedy = qr.argmax(axis=1)
    post = np.exp(lpost[rows, :, action])  # [B, C]
    return action, greedy, post, post[rows, pursued]


def serve_triton(http_port, grpc_port, metrics_port, max_batch):
    """The child: pytriton's Triton with one Python model, until SIGTERM."""
    import onnxruntime as ort
    from pytriton.decorators import batch
    from pytriton.model_config import DynamicBatcher, ModelConfig, Tensor
    from pytriton.triton import Triton, TritonConfig

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sessions = [
        ort.InferenceSession(str(SET_DIR / f"{p}.onnx"), opts, providers=["CPUExecutionProvider"]) for p in POLICIES
    ]
    names = [s.get_inputs()[0].name for s in sessions]

    @batch
    def infer(state, policy):
        q = np.stack([s.run(None, {n: state})[0] for s, n in zip(sessions, names)], axis=1)
        pursued = np.array([POLICIES.index(p.decode()) for p in policy[:, 0]])
        action, greedy, post, leg = head(q, pursued)
        return {
            "q_values": q.astype(np.float32),
            "action": action.astype(np.int64)[:, None],
            "greedy_action": greedy.astype(np.int64)[:, None],
            "posterior": post.astype(np.float32),
            "legibility": leg.astype(np.float32)[:, None],
        }

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    config = TritonConfig(http_port=http_port, grpc_port=grpc_port, metrics_port=metrics_port, exit_timeout_secs=5)
    with Triton(config=config) as t:
        t.bind(
            model_name=MODEL,
            infer_func=infer,
            inputs=[Tensor(name="state", dtype=np.float32, shape=(4,)), Tensor(name="policy", dtype=np.bytes_, shape=(1,))],
            outputs=[
                Tensor(name="q_values", dtype=np.float32, shape=(len(POLICIES), 2)),
                Tensor(name="action", dtype=np.int64, shape=(1,)),
                Tensor(name="greedy_action", dtype=np.int64, shape=(1,)),
                Tensor(name="posterior", dtype=np.float32, shape=(len(POLICIES),)),
                Tensor(name="legibility", dtype=np.float32, shape=(1,)),
            ],
            config=ModelConfig(max_batch_size=max_batch, batcher=DynamicBatcher(max_queue_delay_microseconds=0)),
            strict=False,
        )
        t.run()
        print("triton ready", flush=True)
        stop.wait()


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(url, secs=120):
    import tritonclient.http as httpclient

    c = httpclient.InferenceServerClient(url=url)
    end = time.time() + secs
    while time.time() < end:
        try:
            if c.is_model_ready(MODEL):
                c.close()
                return
        except Exception:
            pass
        time.sleep(0.5)
    sys.exit(f"no model ready at {url} after {secs} s")


def start_triton(max_batch):
    ports = [free_port() for _ in range(3)]
    proc = subprocess.Popen(
        [sys.executable, __file__, "--serve-triton", *map(str, ports), "--max-batch", str(max_batch)],
        stdout=subprocess.DEVNULL,
        stderr=open(os.devnull, "w"),
    )
    s = {"name": "triton", "proc": proc, "http": f"127.0.0.1:{ports[0]}", "grpc": f"127.0.0.1:{ports[1]}", "policy": [1, 1]}
    wait_ready(s["http"])
    return s


def start_legible(binary):
    proc = subprocess.Popen(
        [binary, "serve", "--policies", str(SET), "--addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"],
        stderr=subprocess.PIPE,
        text=True,
    )
    banner = proc.stderr.readline()
    if "listening on http://" not in banner:
        proc.kill()
        sys.exit(f"legible: did not start: {banner}")
    http = banner.split("listening on http://")[1].split()[0].rstrip(",")
    grpc = banner.split("grpc on ")[1].split()[0].rstrip(",")
    return {"name": "legible", "proc": proc, "http": http, "grpc": grpc, "policy": [1]}


def inputs(client, policy_shape):
    s = client.InferInput("state", [1, 4], "FP32")
    s.set_data_from_numpy(STATE)
    p = client.InferInput("policy", policy_shape, "BYTES")
    p.set_data_from_numpy(np.array(["left"], dtype=np.object_).reshape(policy_shape))
    return [s, p]


def lone(server, n, grpc, ready):
    """`n` round trips of one client: infer, or is_server_ready."""
    if grpc:
        import tritonclient.grpc as client
    else:
        import tritonclient.http as client
    c = client.InferenceServerClient(url=server["grpc" if grpc else "http"])
    inp = inputs(client, server["policy"])
    call = c.is_server_ready if ready else (lambda: c.infer(MODEL, inp))
    call()  # warm the connection
    times = []
    for _ in range(n):
        t = time.perf_counter()
        call()
        times.append(time.perf_counter() - t)
    c.close()
    return times


def _load_worker(url, policy_shape, threads, secs, out):
    import tritonclient.http as httpclient

    counts = [0] * threads
    stop = time.perf_counter() + secs

    def run(k):
        c = httpclient.InferenceServerClient(url=url)
        inp = inputs(httpclient, policy_shape)
        while time.perf_counter() < stop:
            c.infer(MODEL, inp)
            counts[k] += 1
        c.close()

    ts = [threading.Thread(target=run, args=(k,)) for k in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    out.put(sum(counts))


def load(server, clients, procs, secs):
    q = mp.Queue()
    ps = [
        mp.Process(target=_load_worker, args=(server["http"], server["policy"], clients // procs, secs, q))
        for _ in range(procs)
    ]
    for p in ps:
        p.start()
    total = sum(q.get() for _ in ps)
    for p in ps:
        p.join()
    return total / secs


def same_answers(servers):
    """Both servers give the same outputs for the benchmark's request."""
    import tritonclient.http as httpclient

    got = []
    for s in servers:
        c = httpclient.InferenceServerClient(url=s["http"])
        r = c.infer(MODEL, inputs(httpclient, s["policy"]))
        got.append({k: r.as_numpy(k) for k in ["q_values", "action", "greedy_action", "posterior", "legibility"]})
        c.close()
    a, b = got
    for k in a:
        if not np.allclose(a[k].reshape(-1), b[k].reshape(-1), rtol=1e-4, atol=1e-5):
            sys.exit(f"the servers disagree on {k}: {a[k]} against {b[k]}")
    print(f"same answers: action {a['action']}, posterior {np.round(a['posterior'], 4)}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default=str(ROOT / "target" / "release" / "legible"))
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--per-round", type=int, default=200)
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--procs", type=int, default=4)
    ap.add_argument("--load-secs", type=float, default=3.0)
    ap.add_argument("--load-rounds", type=int, default=3)
    ap.add_argument("--max-batch", type=int, default=64)
    ap.add_argument("--serve-triton", nargs=3, type=int, metavar=("HTTP", "GRPC", "METRICS"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.serve_triton:
        serve_triton(*a.serve_triton, a.max_batch)
        return

    servers = [start_legible(a.binary)]
    try:
        servers.append(start_triton(a.max_batch))
        same_answers(servers)
        kinds = [("HTTP", False), ("gRPC", True)]
        times = {(s["name"], k, r): [] for s in servers for k, _ in kinds for r in (False, True)}
        for _ in range(a.rounds):
            for s in servers:
                for k, g in kinds:
                    for r in (False, True):
                        times[(s["name"], k, r)] += lone(s, a.per_round, g, r)
        med = {key: statistics.median(v) * 1e6 for key, v in times.items()}
        print(f"lone client, {a.rounds} x {a.per_round} requests each, interleaved, medians:")
        for k, _ in kinds:
            for s in servers:
                inf, rdy = med[(s["name"], k, False)], med[(s["name"], k, True)]
                print(f"  {k:4s} {s['name']:7s} infer {inf:8.1f} us  is_server_ready {rdy:7.1f} us  ({inf / rdy:.2f}x ready)")
            ratio = med[("triton", k, False)] / med[("legible", k, False)]
            print(f"  {k:4s} triton / legible infer: {ratio:.2f}x")
        rates = {s["name"]: [] for s in servers}
        for _ in range(a.load_rounds):
            for s in servers:
                rates[s["name"]].append(load(s, a.clients, a.procs, a.load_secs))
        print(f"{a.clients} HTTP clients over {a.procs} processes, {a.load_rounds} x {a.load_secs} s each, interleaved:")
        med_r = {k: statistics.median(v) for k, v in rates.items()}
        for k, v in med_r.items():
            print(f"  {k:7s} median {v:8.0f} req/s  runs: {[round(x) for x in rates[k]]}")
        print(f"  legible / triton: {med_r['legible'] / med_r['triton']:.2f}x")
    finally:
        for s in servers:
            s["proc"].send_signal(signal.SIGTERM)
        for s in servers:
            try:
                s["proc"].wait(timeout=60)
            except subprocess.TimeoutExpired:
                s["proc"].kill()


if __name__ == "__main__":
    main()
