#!/usr/bin/env python3
"""ort_profile: onnxruntime's time per graph node, to set beside
`legible bench MODEL --profile` (same model, batch and thread count).

    ~/.cache/legible-peers/venv/bin/python scripts/peers/ort_profile.py \
        tests/fixtures/onnx/nature_cnn/legacy.onnx --batch 256 --threads 1

Runs the model `--calls` times with onnxruntime's profiler on (which adds a
few microseconds per node) and prints, per node, the median of its
`*_kernel_time` events, in execution order, then their sum. Node names are
onnxruntime's after its own fusions (a Conv+Relu reads `/Relu_output_0_nchwc`
and so on). Inputs as in ort_runner.py: floats uniform in [0, 1), integers in
{0, 1}. Needs onnxruntime and numpy (the venv bench_peers.py makes).
"""
import argparse
import collections
import json
import os
import tempfile

import numpy as np
import onnxruntime as ort


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--calls", type=int, default=0, help="default: 2000 at batch <= 64, else 30")
    args = ap.parse_args()
    calls = args.calls or (2000 if args.batch <= 64 else 30)

    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    so.inter_op_num_threads = 1
    so.enable_profiling = True
    so.profile_file_prefix = os.path.join(tempfile.mkdtemp(prefix="ort_profile_"), "p")
    sess = ort.InferenceSession(args.model, so, providers=["CPUExecutionProvider"])
    feeds = {}
    rng = np.random.default_rng(0)
    for i in sess.get_inputs():
        shape = [d if isinstance(d, int) else args.batch for d in i.shape]
        if i.shape and not isinstance(i.shape[0], int):
            shape[0] = args.batch
        if "float" in i.type:
            feeds[i.name] = rng.random(shape, dtype=np.float32)
        else:
            feeds[i.name] = (rng.random(shape) > 0.5).astype(np.int64)
    for _ in range(calls):
        sess.run(None, feeds)
    events = json.load(open(sess.end_profiling()))

    times = collections.OrderedDict()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            key = (e["name"][: -len("_kernel_time")], e["args"].get("op_name", "?"))
            times.setdefault(key, []).append(e["dur"])
    total = 0.0
    print(f"{'op':14} {'node':44} {'median_us':>10}")
    for (name, op), d in times.items():
        d.sort()
        med = d[len(d) // 2]
        total += med
        print(f"{op:14} {name:44} {med:10.1f}")
    print(f"{'':14} {'sum of medians':44} {total:10.1f}")


if __name__ == "__main__":
    main()
