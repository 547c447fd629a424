#!/usr/bin/env python3
"""Round trips and throughput of `legible serve` against a do-nothing
server on the same stack, with tritonclient (HTTP, keep-alive, default
binary mode; and gRPC when the server has --grpc-addr).

The do-nothing server is `legible serve --bench-echo`: the same binary,
axum stack and routes, but /infer answers the bytes of its first real
answer without parsing the request or touching the engine. Servers are
measured interleaved (round-robin rounds), and the medians compared.

    python scripts/bench_serve.py --rounds 20 --per-round 200 --clients 64

`--baseline OTHER_BINARY` adds a fifth server, `legible serve` from that
binary (say, a build of the previous commit), measured in the same rounds:
a before/after comparison on one noisy machine. Triton itself is
`scripts/bench_triton.py`.

Needs tritonclient[http,grpc] and numpy (scripts/test installs them into
target/py-venv).
"""

import argparse
import multiprocessing as mp
import pathlib
import signal
import statistics
import subprocess
import sys
import threading
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
SET = ROOT / "models" / "cartpole-targets" / "set.toml"
MODEL = "cartpole-targets"


def start(binary, name, extra):
    proc = subprocess.Popen(
        [binary, "serve", "--policies", str(SET), "--addr", "127.0.0.1:0", *extra],
        stderr=subprocess.PIPE,
        text=True,
    )
    banner = proc.stderr.readline()
    if "listening on http://" not in banner:
        proc.kill()
        sys.exit(f"{name}: did not start: {banner}")
    http = banner.split("listening on http://")[1].split()[0].rstrip(",")
    grpc = None
    if "grpc on " in banner:
        grpc = banner.split("grpc on ")[1].split()[0].rstrip(",")
    return {"name": name, "proc": proc, "http": http, "grpc": grpc}


def http_inputs(httpclient):
    s = httpclient.InferInput("state", [1, 4], "FP32")
    s.set_data_from_numpy(np.array([[0.01, -0.02, 0.03, 0.04]], dtype=np.float32))
    p = httpclient.InferInput("policy", [1], "BYTES")
    p.set_data_from_numpy(np.array(["left"], dtype=np.object_))
    return [s, p]


def lone_http(server, n):
    import tritonclient.http as httpclient

    c = httpclient.InferenceServerClient(url=server["http"])
    inputs = http_inputs(httpclient)
    c.infer(MODEL, inputs)  # warm the connection
    times = []
    for _ in range(n):
        t = time.perf_counter()
        c.infer(MODEL, inputs)
        times.append(time.perf_counter() - t)
    c.close()
    return times


def lone_ready(server, n, grpc=False):
    """The same client's is_server_ready round trip: the floor an infer is
    held to (issue 27's target: infer within 1.3x of it)."""
    if grpc:
        import tritonclient.grpc as client
    else:
        import tritonclient.http as client

    c = client.InferenceServerClient(url=server["grpc" if grpc else "http"])
    c.is_server_ready()
    times = []
    for _ in range(n):
        t = time.perf_counter()
        c.is_server_ready()
        times.append(time.perf_counter() - t)
    c.close()
    return times


def lone_grpc(server, n):
    import tritonclient.grpc as grpcclient

    c = grpcclient.InferenceServerClient(url=server["grpc"])
    s = grpcclient.InferInput("state", [1, 4], "FP32")
    s.set_data_from_numpy(np.array([[0.01, -0.02, 0.03, 0.04]], dtype=np.float32))
    p = grpcclient.InferInput("policy", [1], "BYTES")
    p.set_data_from_numpy(np.array(["left"], dtype=np.object_))
    c.infer(MODEL, [s, p])
    times = []
    for _ in range(n):
        t = time.perf_counter()
        c.infer(MODEL, [s, p])
        times.append(time.perf_counter() - t)
    c.close()
    return times


def _load_worker(url, threads, secs, out):
    import tritonclient.http as httpclient

    counts = [0] * threads
    stop = time.perf_counter() + secs

    def run(k):
        c = httpclient.InferenceServerClient(url=url)
        inputs = http_inputs(httpclient)
        while time.perf_counter() < stop:
            c.infer(MODEL, inputs)
            counts[k] += 1

    ts = [threading.Thread(target=run, args=(k,)) for k in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    out.put(sum(counts))


def load(server, clients, procs, secs):
    """Requests/s of `clients` closed-loop clients over `procs` processes."""
    q = mp.Queue()
    ps = [mp.Process(target=_load_worker, args=(server["http"], clients // procs, secs, q)) for _ in range(procs)]
    for p in ps:
        p.start()
    total = sum(q.get() for _ in ps)
    for p in ps:
        p.join()
    return total / secs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default=str(ROOT / "target" / "release" / "legible"))
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--per-round", type=int, default=200)
    ap.add_argument("--clients", type=int, default=64)
    ap.add_argument("--procs", type=int, default=4)
    ap.add_argument("--load-secs", type=float, default=3.0)
    ap.add_argument("--load-rounds", type=int, default=3)
    ap.add_argument("--baseline", help="another legible binary, served as 'baseline' in the same rounds")
    ap.add_argument("--grpc", action="store_true", help="also the gRPC lone client (servers get --grpc-addr)")
    a = ap.parse_args()

    grpc = ["--grpc-addr", "127.0.0.1:0"] if a.grpc else []
    servers = [
        start(a.binary, "legible", grpc),
        start(a.binary, "do-nothing", ["--bench-echo", *grpc]),
        start(a.binary, "batching off", ["--max-batch", "1", *grpc]),
        # Every request through the queue and the engine thread, a lone one
        # too: the design before the inline path.
        start(a.binary, "queue only", ["--bench-no-inline", *grpc]),
    ]
    if a.baseline:
        servers.append(start(a.baseline, "baseline", grpc))
    try:
        lone = {s["name"]: [] for s in servers}
        lone_g = {s["name"]: [] for s in servers}
        ready, ready_g = [], []
        for _ in range(a.rounds):
            for s in servers:
                lone[s["name"]] += lone_http(s, a.per_round)
                if a.grpc:
                    lone_g[s["name"]] += lone_grpc(s, a.per_round)
            ready += lone_ready(servers[0], a.per_round)
            if a.grpc:
                ready_g += lone_ready(servers[0], a.per_round, grpc=True)
        med = {k: statistics.median(v) * 1e6 for k, v in lone.items()}
        rdy = statistics.median(ready) * 1e6
        print(f"lone client, tritonclient HTTP binary, {a.rounds} x {a.per_round} requests each, interleaved:")
        print(f"  {'is_server_ready':13s} median {rdy:8.1f} us")
        for k, v in med.items():
            print(f"  {k:13s} median {v:8.1f} us  ({v / med['do-nothing']:.2f}x do-nothing, {v / rdy:.2f}x is_server_ready)")
        if a.grpc:
            med_g = {k: statistics.median(v) * 1e6 for k, v in lone_g.items()}
            rdy_g = statistics.median(ready_g) * 1e6
            print("lone client, tritonclient gRPC:")
            print(f"  {'is_server_ready':13s} median {rdy_g:8.1f} us")
            for k, v in med_g.items():
                print(f"  {k:13s} median {v:8.1f} us  ({v / med[k]:.2f}x its HTTP, {v / rdy_g:.2f}x is_server_ready)")
        rates = {s["name"]: [] for s in servers}
        for _ in range(a.load_rounds):
            for s in servers:
                rates[s["name"]].append(load(s, a.clients, a.procs, a.load_secs))
        med_r = {k: statistics.median(v) for k, v in rates.items()}
        print(f"{a.clients} clients over {a.procs} processes, {a.load_rounds} x {a.load_secs} s each, interleaved:")
        for k, v in med_r.items():
            print(
                f"  {k:13s} median {v:8.0f} req/s  ({v / med_r['do-nothing']:.2f}x do-nothing, "
                f"{v / med_r['batching off']:.2f}x batching off)  runs: {[round(x) for x in rates[k]]}"
            )
    finally:
        for s in servers:
            s["proc"].send_signal(signal.SIGTERM)
            s["proc"].wait(timeout=60)


if __name__ == "__main__":
    main()
