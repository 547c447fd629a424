#!/usr/bin/env python3
"""A/B timing of two `legible` binaries on the same models, in one run.

    python3 scripts/bench_ab.py --a OLD/legible --b target/release/legible \
        --batch 1,256 --rounds 3 MODEL.onnx [MODEL.onnx ...] [--policies SET.toml ...]

Each round runs `legible bench ... --json` once per binary per model, the
order of A and B alternating between rounds, so drift on a shared machine
hits both alike. Prints, per model and batch, the median over rounds of
each binary's median microseconds per call and the ratio B / A (below 1:
B is faster). Standard library only.
"""

import argparse
import json
import statistics
import subprocess
import sys


def bench(binary, target, batches, threads, min_time_ms):
    cmd = [binary, "--threads", str(threads), "bench"]
    cmd += ["--policies", target] if target.endswith(".toml") else [target]
    cmd += ["--batch", batches, "--json", "--min-time-ms", str(min_time_ms)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    rows = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    return {r["batch"]: r["median_us"] for r in rows if "median_us" in r and "step" not in r}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", required=True, help="baseline binary")
    ap.add_argument("--b", required=True, help="candidate binary")
    ap.add_argument("--batch", default="1,256")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--min-time-ms", type=int, default=1000)
    ap.add_argument("targets", nargs="+", help="ONNX models or set TOML files")
    args = ap.parse_args()

    times = {}  # (target, batch, "a"|"b") -> [median_us per round]
    for rnd in range(args.rounds):
        order = [("a", args.a), ("b", args.b)]
        if rnd % 2:
            order.reverse()
        for target in args.targets:
            for tag, binary in order:
                for batch, us in bench(binary, target, args.batch, args.threads, args.min_time_ms).items():
                    times.setdefault((target, batch, tag), []).append(us)
        print(f"round {rnd + 1}/{args.rounds} done", file=sys.stderr)

    print(f"threads {args.threads}, {args.rounds} rounds, median of per-round medians (us)")
    print(f"| model | batch | A us | B us | B / A |")
    print(f"|---|---:|---:|---:|---:|")
    for target in args.targets:
        for batch in sorted({b for (t, b, _) in times if t == target}):
            a = statistics.median(times[(target, batch, "a")])
            b = statistics.median(times[(target, batch, "b")])
            print(f"| {target} | {batch} | {a:.2f} | {b:.2f} | {b / a:.3f} |")


if __name__ == "__main__":
    main()
