#!/usr/bin/env python3
"""ort_runner: the onnxruntime side of scripts/bench_peers.py.

Same CLI contract as `legible bench`:

    python ort_runner.py MODEL [MODEL...] --batch 1,8,64,256 --json \
        [--warmup-ms N] [--iters N] [--threads T]

prints one JSON object per batch size:

    {"model": ..., "engine": "onnxruntime", "batch": B, "median_us": ..,
     "p99_us": .., "rows_per_s": .., "threads": T, ...}

One InferenceSession per model (CPUExecutionProvider, intra_op_num_threads=T,
inter_op_num_threads=1, sequential execution, ORT_ENABLE_ALL graph
optimizations), created once and used for every batch size (ORT handles the
symbolic batch dim itself). Each `sess.run(None, feeds)` call is timed with
time.perf_counter_ns() after the warm-up; this is what a Python user of ORT
pays, Python call overhead included. Several MODELs (a policy set) are run one
after another per timed call.

Inputs are random, from each model's declared inputs: float inputs uniform in
[0, 1), integer inputs in {0, 1}, bool inputs random; a symbolic or unknown
first dim takes the batch size. Needs only onnxruntime and numpy.
"""
import argparse
import json
import sys
import time

import numpy as np
import onnxruntime as ort

ORT_TYPES = {
    "tensor(float)": np.float32,
    "tensor(double)": np.float64,
    "tensor(float16)": np.float16,
    "tensor(int64)": np.int64,
    "tensor(int32)": np.int32,
    "tensor(int16)": np.int16,
    "tensor(int8)": np.int8,
    "tensor(uint8)": np.uint8,
    "tensor(uint16)": np.uint16,
    "tensor(uint32)": np.uint32,
    "tensor(uint64)": np.uint64,
    "tensor(bool)": np.bool_,
}


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="+", help="ONNX model(s); several = a policy set run sequentially")
    p.add_argument("--batch", default="1,8,64,256")
    p.add_argument("--json", action="store_true")
    p.add_argument("--warmup-ms", type=float, default=200.0)
    p.add_argument("--iters", type=int, default=0, help="timed calls per batch size (0: about 1 s worth, 20..100000)")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    a.models = [m for arg in a.models for m in arg.split(",") if m]
    a.batch = [int(b) for b in a.batch.split(",") if b.strip()]
    return a


def make_session(path, threads):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(path, sess_options=so, providers=["CPUExecutionProvider"])


def make_feeds(sess, path, batch, rng):
    feeds = {}
    for i, inp in enumerate(sess.get_inputs()):
        dtype = ORT_TYPES.get(inp.type)
        if dtype is None:
            raise RuntimeError(f"{path}: input {inp.name} has unsupported type {inp.type}")
        shape = []
        for d, dim in enumerate(inp.shape):
            if isinstance(dim, int) and dim >= 0:
                if d == 0 and dim != batch:
                    raise RuntimeError(f"{path}: input {inp.name} has a fixed first dim {dim}, cannot run batch {batch}")
                shape.append(dim)
            elif d == 0:
                shape.append(batch)
            else:
                raise RuntimeError(f"{path}: input {inp.name} dim {d} ({dim!r}) is symbolic and is not the batch dim")
        if np.issubdtype(dtype, np.floating):
            x = rng.random(shape, dtype=np.float32).astype(dtype)
        elif dtype is np.bool_:
            x = rng.integers(0, 2, size=shape).astype(np.bool_)
        else:
            x = rng.integers(0, 2, size=shape).astype(dtype)
        feeds[inp.name] = x
    return feeds


def main(argv):
    a = parse_args(argv)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    sessions = [(path, make_session(path, a.threads)) for path in a.models]
    load_ms = (time.perf_counter() - t0) * 1e3
    label = ",".join(a.models)
    for batch in a.batch:
        work = [(sess, make_feeds(sess, path, batch, rng)) for path, sess in sessions]

        def call():
            for sess, feeds in work:
                sess.run(None, feeds)

        # warm-up: at least 3 calls, then until warmup_ms has elapsed.
        w0 = time.perf_counter_ns()
        wn = 0
        while wn < 3 or (time.perf_counter_ns() - w0) < a.warmup_ms * 1e6:
            call()
            wn += 1
        per_call_s = (time.perf_counter_ns() - w0) / 1e9 / wn
        iters = a.iters if a.iters > 0 else min(max(int(np.ceil(1.0 / per_call_s)), 20), 100_000)
        samples = np.empty(iters, dtype=np.float64)
        pc = time.perf_counter_ns
        cpu0, wall0 = time.process_time_ns(), pc()
        for k in range(iters):
            s = pc()
            call()
            samples[k] = pc() - s
        # mean wall and process CPU time (all threads) per call over the timed loop
        mean_us = (pc() - wall0) / 1e3 / iters
        cpu_us = (time.process_time_ns() - cpu0) / 1e3 / iters
        samples /= 1e3
        median = float(np.percentile(samples, 50))
        p99 = float(np.percentile(samples, 99))
        rec = {
            "model": label,
            "engine": "onnxruntime",
            "batch": batch,
            "median_us": round(median, 3),
            "p99_us": round(p99, 3),
            "rows_per_s": round(batch / (median * 1e-6), 1),
            "threads": a.threads,
            "iters": iters,
            "mean_us": round(mean_us, 3),
            "cpu_us": round(cpu_us, 3),
            "load_ms": round(load_ms, 1),
            "ort_version": ort.__version__,
        }
        if a.json:
            print(json.dumps(rec), flush=True)
        else:
            print(f"{label} onnxruntime batch={batch} median={median:.1f}us p99={p99:.1f}us "
                  f"rows/s={rec['rows_per_s']:.0f} threads={a.threads} iters={iters}", flush=True)


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except Exception as e:  # one line, so that the harness can quote it
        msg = " ".join(f"{type(e).__name__}: {e}".split())
        print(f"error: {msg}", file=sys.stderr)
        sys.exit(1)
