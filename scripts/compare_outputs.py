#!/usr/bin/env python3
"""Compare two outputs of the `legible` CLI (.npy or .npz) array by array.

    compare_outputs.py A.npz B.npz [--rtol 1e-5] [--atol 1e-5] [--label NAME]

Floating arrays must agree within `atol + rtol * |A|` (NaN where the other
has NaN, infinities equal); integer and boolean arrays (actions) exactly.
Both files must hold the same arrays with the same shapes and dtypes.
Prints one line, `ok` or what differs, and exits 1 on a difference.
scripts/test-aarch64 uses it to hold the aarch64 CLI to the x86 answers.
"""

import argparse
import sys

import numpy as np


def arrays(path):
    data = np.load(path, allow_pickle=False)
    if isinstance(data, np.ndarray):
        return {"": data}
    return {k: data[k] for k in data.files}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--rtol", type=float, default=1e-5)
    ap.add_argument("--atol", type=float, default=1e-5)
    ap.add_argument("--label", default=None)
    args = ap.parse_args()
    label = args.label or f"{args.a} vs {args.b}"
    a, b = arrays(args.a), arrays(args.b)
    problems = []
    if sorted(a) != sorted(b):
        problems.append(f"arrays differ: {sorted(a)} vs {sorted(b)}")
    worst = 0.0
    for name in sorted(set(a) & set(b)):
        x, y = a[name], b[name]
        if x.shape != y.shape or x.dtype != y.dtype:
            problems.append(f"{name}: {x.dtype}{list(x.shape)} vs {y.dtype}{list(y.shape)}")
            continue
        if np.issubdtype(x.dtype, np.floating):
            xf, yf = x.astype(np.float64), y.astype(np.float64)
            same_nan = np.isnan(xf) == np.isnan(yf)
            finite = np.isfinite(xf) & np.isfinite(yf)
            same_inf = np.where(np.isinf(xf) | np.isinf(yf), xf == yf, True)
            diff = np.where(finite, np.abs(xf - yf), 0.0)
            bad = ~same_nan | ~same_inf | (diff > args.atol + args.rtol * np.abs(np.where(finite, xf, 0.0)))
            if diff.size:
                worst = max(worst, float(diff.max()))
            if bad.any():
                i = np.unravel_index(np.argmax(bad), bad.shape)
                problems.append(f"{name}: {int(bad.sum())} of {bad.size} values differ, first at {list(i)}: {x[i]} vs {y[i]}")
        elif not np.array_equal(x, y):
            i = np.unravel_index(np.argmax(x != y), x.shape)
            problems.append(f"{name}: {int((x != y).sum())} of {x.size} differ, first at {list(i)}: {x[i]} vs {y[i]}")
    if problems:
        print(f"{label}: DIFFERS: " + "; ".join(problems))
        return 1
    print(f"{label}: ok ({len(a)} arrays, max |diff| {worst:.3g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
