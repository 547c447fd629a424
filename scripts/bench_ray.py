#!/usr/bin/env python3
"""legible.ray's benchmarks (issue 33's targets), on this machine:

- a lone HTTP client's /v1/act latency through the Serve deployment,
  against a do-nothing Serve deployment in the same run (target: within
  1.2x), against calling the package in-process, and against `legible
  serve`; the same at 16 concurrent clients;
- throughput (requests/s) with 1 and 2 replicas at 16 and 64 concurrent
  clients (and the do-nothing deployment's and `legible serve`'s at the
  same loads, for the bound);
- Ray Data: states/s of BatchPredictor over 100,000 CartPole states at
  concurrency 1 and 2, against one process calling PolicySet.act on the
  same batches;
- what an id-keyed episode step costs over a client-carried one (the
  EpisodeStore actor's round trips).

Ray binds the machine's interface, so run it in a network namespace of its
own, with `legible` built (`cargo build --release --bin legible`) and
legible[ray] installed:

    unshare -n bash -c 'ip link set lo up && python scripts/bench_ray.py'

Prints a markdown table (medians, p99, ratios) and writes --json.
"""

import argparse
import http.client
import json
import multiprocessing as mp
import os
import pathlib
import platform
import re
import statistics
import subprocess
import threading
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
SET = ROOT / "models" / "cartpole-targets" / "set.toml"
PORT = 8000


def cpu_name():
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor()


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


# -------------------------------------------------------------- clients --


def lone(host, port, path, body, n, warmup=50):
    """n sequential requests on one keep-alive connection: latencies (s)."""
    c = http.client.HTTPConnection(host, port)
    hdr = {"content-type": "application/json"}
    out = []
    for i in range(n + warmup):
        t = time.perf_counter()
        c.request("POST", path, body, hdr)
        r = c.getresponse()
        r.read()
        if r.status != 200:
            raise RuntimeError(f"{path}: HTTP {r.status}")
        if i >= warmup:
            out.append(time.perf_counter() - t)
    c.close()
    return out


def _threads(args):
    host, port, path, body, threads, duration = args
    lat, lock, stop = [], threading.Lock(), time.perf_counter() + duration
    errors = [0]

    def run():
        c = http.client.HTTPConnection(host, port)
        hdr = {"content-type": "application/json"}
        mine = []
        while time.perf_counter() < stop:
            t = time.perf_counter()
            try:
                c.request("POST", path, body, hdr)
                r = c.getresponse()
                r.read()
                ok = r.status == 200
            except (OSError, http.client.HTTPException):
                c.close()
                c = http.client.HTTPConnection(host, port)
                ok = False
            if ok:
                mine.append(time.perf_counter() - t)
            else:
                errors[0] += 1
        with lock:
            lat.extend(mine)

    ts = [threading.Thread(target=run) for _ in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    return lat, errors[0]


def concurrent(host, port, path, body, clients, duration, procs=2):
    """`clients` keep-alive clients (threads in `procs` processes) for
    `duration` s: (latencies, requests/s, errors)."""
    per = [clients // procs + (1 if i < clients % procs else 0) for i in range(procs)]
    with mp.get_context("fork").Pool(procs) as pool:
        # A short warm-up so every connection is open.
        pool.map(_threads, [(host, port, path, body, k, 0.5) for k in per])
        t = time.perf_counter()
        parts = pool.map(_threads, [(host, port, path, body, k, duration) for k in per])
        wall = time.perf_counter() - t
    lat = [x for p, _ in parts for x in p]
    return lat, len(lat) / wall, sum(e for _, e in parts)


# ---------------------------------------------------------------- Serve --


def start_legible_serve():
    bin_ = os.environ.get("LEGIBLE_BIN", str(ROOT / "target" / "release" / "legible"))
    p = subprocess.Popen(
        [bin_, "serve", "--policies", str(SET), "--addr", "127.0.0.1:0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    for line in p.stdout:
        m = re.search(r"listening on http://127.0.0.1:(\d+)", line)
        if m:
            threading.Thread(target=lambda: [None for _ in p.stdout], daemon=True).start()
            return p, int(m.group(1))
    raise RuntimeError("legible serve did not start")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--requests", type=int, default=1000, help="lone-client requests per path")
    ap.add_argument("--duration", type=float, default=5.0, help="seconds per concurrent measurement")
    ap.add_argument("--data-states", type=int, default=100_000)
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args()

    import ray
    from ray import serve
    from starlette.responses import Response

    import legible
    import legible.ray as lr
    from legible import _serve as wire

    states = np.load(ROOT / "models" / "cartpole-targets" / "states.npy")
    body = json.dumps({"state": states[0].tolist(), "policy": "left"}).encode()
    results = {"cpu": cpu_name(), "cores": os.cpu_count(), "ray": ray.__version__, "legible": legible.__version__}
    rows = []

    def row(name, lat, extra=""):
        med, p99 = statistics.median(lat) * 1e3, pct(lat, 0.99) * 1e3
        results.setdefault("latency_ms", {})[name] = {"median": med, "p99": p99, "n": len(lat)}
        rows.append(f"| {name} | {med:.3f} | {p99:.3f} | {extra} |")
        return med

    ls_proc, ls_port = start_legible_serve()
    ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False, configure_logging=False)
    serve.start(http_options={"host": "127.0.0.1", "port": PORT})

    @serve.deployment(ray_actor_options={"num_cpus": 0.5}, max_ongoing_requests=128)
    class Nothing:
        """Reads the request, answers canned bytes: Serve's own floor."""

        def __init__(self, answer: bytes):
            self.answer = answer

        async def __call__(self, request):
            await request.body()
            return Response(self.answer, media_type="application/json")

    def deploy(replicas, name="legible", route="/", **kw):
        serve.run(
            lr.build(str(SET), num_replicas=replicas, num_cpus=0.5, max_batch_size=64, store_name="bench", **kw),
            name=name,
            route_prefix=route,
        )

    deploy(1)
    c = http.client.HTTPConnection("127.0.0.1", PORT)
    c.request("POST", "/v1/act", body, {"content-type": "application/json"})
    answer = c.getresponse().read()
    c.close()
    serve.run(Nothing.bind(answer), name="nothing", route_prefix="/nothing")
    deploy(1, name="queued", route="/queued", inline=False)

    # -- in-process: the package alone, and the protocol layer around it --
    s = legible.PolicySet.load(SET)
    one = states[:1].copy()
    m = wire.ModelInfo.of(s)
    for _ in range(2000):
        s.act(one, "left")
    t, n = time.perf_counter(), 20000
    for _ in range(n):
        s.act(one, "left")
    act_s = (time.perf_counter() - t) / n
    t, n = time.perf_counter(), 5000
    for _ in range(n):
        req = wire.parse_act(m, body)
        out = wire.compute(s, [req.job])[0]
        wire.dumps(wire.act_row(out, 0, req.names[0], None))
    wire_s = (time.perf_counter() - t) / n
    results["in_process_us"] = {"PolicySet.act": act_s * 1e6, "parse+act+JSON": wire_s * 1e6}

    # -- a lone client, interleaved in rounds so drift hits every path alike --
    paths = {
        "Serve legible.ray /v1/act": (PORT, "/v1/act"),
        "Serve do-nothing deployment": (PORT, "/nothing"),
        "legible serve /v1/act": (ls_port, "/v1/act"),
    }
    lone_paths = dict(paths, **{"Serve legible.ray, inline off (through @serve.batch)": (PORT, "/queued/v1/act")})
    lat = {k: [] for k in lone_paths}
    rounds = 5
    for _ in range(rounds):
        for k, (port, path) in lone_paths.items():
            lat[k] += lone("127.0.0.1", port, path, body, args.requests // rounds)
    rows.append("| lone client (1) | median ms | p99 ms | |")
    rows.append("|---|---|---|---|")
    med = {k: row(k, v) for k, v in lat.items()}
    ratio = med["Serve legible.ray /v1/act"] / med["Serve do-nothing deployment"]
    results["lone_ratio_vs_nothing"] = ratio
    rows.append(
        f"| in-process PolicySet.act (one state) | {act_s * 1e3:.4f} | | parse + act + JSON: {wire_s * 1e3:.4f} ms |"
    )
    rows.append(f"| **Serve legible / do-nothing** | **{ratio:.2f}x** | | target <= 1.2x |")
    rows.append(
        f"| Serve legible / in-process act | {med['Serve legible.ray /v1/act'] / (act_s * 1e3):.0f}x | | |"
    )
    rows.append(
        f"| Serve legible / legible serve | {med['Serve legible.ray /v1/act'] / med['legible serve /v1/act']:.1f}x | | |"
    )

    # -- episodes: what the store costs per step --
    eid_body = lambda i: json.dumps({"state": states[0].tolist(), "policy": "left", "episode": f"b-{i}"}).encode()
    carried = json.dumps({"state": states[0].tolist(), "policy": "left", "episode_state": {}}).encode()
    ep_lat = {"client-carried step (episode_state)": [], "id-keyed step (EpisodeStore)": []}
    for r in range(rounds):
        ep_lat["client-carried step (episode_state)"] += lone("127.0.0.1", PORT, "/v1/act", carried, args.requests // rounds)
        ep_lat["id-keyed step (EpisodeStore)"] += lone("127.0.0.1", PORT, "/v1/act", eid_body(r), args.requests // rounds)
    rows.append("| episode step, lone client | median ms | p99 ms | |")
    for k, v in ep_lat.items():
        row(k, v)

    # -- 16 concurrent clients --
    rows.append("| 16 concurrent clients | median ms | p99 ms | requests/s |")
    handle = serve.get_app_handle("legible")
    before = handle.stats.remote().result()
    for k, (port, path) in paths.items():
        l16, rps, err = concurrent("127.0.0.1", port, path, body, 16, args.duration)
        extra = f"{rps:.0f}" + (f" ({err} errors)" if err else "")
        if path == "/v1/act" and port == PORT:
            after = handle.stats.remote().result()
            per_call = (after["requests"] - before["requests"]) / max(1, after["engine_calls"] - before["engine_calls"])
            extra += f"; {per_call:.1f} requests per engine call"
            results["c16_requests_per_engine_call"] = per_call
        row(k + " @16", l16, extra)
        results.setdefault("c16_rps", {})[k] = rps

    # -- throughput: replicas x clients --
    rows.append("| throughput | median ms | p99 ms | requests/s |")
    for replicas in (1, 2):
        deploy(replicas)
        for clients in (16, 64):
            lt, rps, err = concurrent("127.0.0.1", PORT, "/v1/act", body, clients, args.duration)
            name = f"Serve legible.ray, {replicas} replica{'s' if replicas > 1 else ''}, {clients} clients"
            row(name, lt, f"{rps:.0f}" + (f" ({err} errors)" if err else ""))
            results.setdefault("throughput_rps", {})[f"{replicas}x{clients}"] = rps
    for clients in (16, 64):
        lt, rps, _ = concurrent("127.0.0.1", PORT, "/nothing", body, clients, args.duration)
        row(f"Serve do-nothing, 1 replica, {clients} clients", lt, f"{rps:.0f}")
        lt, rps, _ = concurrent("127.0.0.1", ls_port, "/v1/act", body, clients, args.duration)
        row(f"legible serve, {clients} clients", lt, f"{rps:.0f}")
    serve.delete("queued")
    serve.delete("nothing")
    serve.shutdown()
    ls_proc.terminate()

    # -- Ray Data --
    rng = np.random.default_rng(0)
    base = np.tile(states, (args.data_states // len(states) + 1, 1))[: args.data_states]
    many = (base + rng.normal(0, 0.05, base.shape)).astype(np.float32)
    batch = 5000
    t = time.perf_counter()
    for i in range(0, len(many), batch):
        s.act(many[i : i + batch], "left")
    loop = len(many) / (time.perf_counter() - t)
    rows.append("| Ray Data, 100,000 CartPole states | states/s | | vs one-process loop |")
    rows.append(f"| one process, PolicySet.act on batches of {batch} | {loop:,.0f} | | 1.00x |")
    results["data_states_per_s"] = {"loop": loop}
    blocks = np.array_split(many, len(many) // batch)
    for conc in (1, 2):
        runs = []
        for _ in range(2):
            ds = ray.data.from_numpy(blocks).map_batches(
                lr.BatchPredictor,
                fn_constructor_kwargs={"policies": str(SET), "policy": "left"},
                batch_size=batch,
                concurrency=conc,
                num_cpus=1,
                batch_format="numpy",
            )
            t0, first, first_rows, n = time.perf_counter(), None, 0, 0
            for b in ds.iter_batches(batch_size=None, batch_format="numpy"):
                if first is None:
                    first, first_rows = time.perf_counter(), len(b["action"])
                n += len(b["action"])
            end = time.perf_counter()
            assert n == len(many)
            runs.append((n / (end - t0), (n - first_rows) / (end - first)))
        e2e, steady = max(r[0] for r in runs), max(r[1] for r in runs)
        results["data_states_per_s"][f"concurrency {conc}"] = {"end_to_end": e2e, "after_first_batch": steady}
        rows.append(
            f"| map_batches(BatchPredictor), concurrency {conc} | {e2e:,.0f} | | {e2e / loop:.3f}x end to end "
            f"(actors start in it); {steady:,.0f} states/s = {steady / loop:.2f}x once the first batch is out |"
        )
    ray.shutdown()

    print(f"\nCPU: {results['cpu']} ({results['cores']} cores), Ray {results['ray']}\n")
    print("\n".join(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
