#!/usr/bin/env python3
"""Write the onnx package's backend node test cases to a folder, for the
conformance runner (crates/onnx/tests/conformance.rs).

    onnx_node_cases.py OUT [--onnxruntime]

`onnx.backend.test.case.node.collect_testcases()` builds every case in
memory (2,228 in onnx 1.24): a one-node model, or the same node's function
expansion, with its inputs, expected outputs and tolerance. Each case goes
to `OUT/<name>/`: `model.onnx` and `<k>/input_<i>.npy`, `<k>/output_<i>.npy`
per data set `k`. `OUT/manifest.json` lists the cases: name, rtol, atol,
the op types of every node (subgraphs included; `domain:Op` outside the
default domain), `op` (the op under test: a function expansion's is the
op it expands), and `skip`, the reason a case cannot be handed to an
engine as `.npy` arrays (a sequence or optional input, a string or FP8
array), which the runner counts as a refusal.

With `--onnxruntime`, each case also runs through onnxruntime (when it is
installed) and the manifest records its verdict, compared as the runner
compares legible's: same shapes and dtypes, values within the case's
rtol/atol (NaN equal to NaN), so the book can publish both figures.

Nothing here is committed: OUT is under target/ (scripts/test writes
target/onnx-node-cases).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
import warnings

import numpy as np

# The dtypes an .npy file holds portably (no pickles, no ml_dtypes voids).
NPY_KINDS = {"b", "i", "u", "f"}


def op_types(graph, out: set[str]) -> None:
    for node in graph.node:
        out.add(node.op_type if node.domain in ("", "ai.onnx") else f"{node.domain}:{node.op_type}")
        for attr in node.attribute:
            if attr.HasField("g"):
                op_types(attr.g, out)
            for g in attr.graphs:
                op_types(g, out)


def main_op(ops: list[str]) -> str:
    """The op a multi-node case is about: the one left besides Constant and
    Identity, else an op outside the default domain, else control flow."""
    rest = [o for o in ops if o not in ("Constant", "Identity")]
    for pick in (
        rest if len(rest) == 1 else [],
        [o for o in rest if ":" in o],
        [o for o in rest if o in ("If", "Loop", "Scan")],
    ):
        if pick:
            return pick[0]
    return "+".join(ops)


def plain(value):
    """A numpy scalar as a 0-d array, a TensorProto as its array (how
    onnx's own backend runner reads them); anything else as given."""
    from onnx import TensorProto, numpy_helper

    if isinstance(value, np.generic):
        return np.asarray(value)
    if isinstance(value, TensorProto):
        return numpy_helper.to_array(value)
    return value


def array_problem(value, what: str) -> str | None:
    if not isinstance(value, np.ndarray):
        kind = type(value).__name__
        return f"{what} is a {kind} (sequence or optional value), not a tensor"
    # ml_dtypes (bfloat16, float8*, int4) are not builtin numpy dtypes.
    if type(value.dtype).__module__ != "numpy.dtypes" or value.dtype.kind not in NPY_KINDS:
        return f"{what} has element type {value.dtype}, which .npy cannot hold portably"
    return None


def same(expected: np.ndarray, got, rtol: float, atol: float) -> str | None:
    """None when `got` matches, else why not (the runner's rule)."""
    got = np.asarray(got)
    if got.dtype != expected.dtype:
        return f"dtype {got.dtype}, expected {expected.dtype}"
    # numpy's assert_allclose lets a 0-d array stand for one element.
    scalar_vs_one = (got.ndim == 0 or expected.ndim == 0) and got.size == expected.size == 1
    if got.shape != expected.shape and not scalar_vs_one:
        return f"shape {got.shape}, expected {expected.shape}"
    if expected.dtype.kind not in "fc":
        return None if np.array_equal(got.reshape(-1), expected.reshape(-1)) else "values differ"
    e = expected.astype(np.float64).reshape(-1)
    g = got.astype(np.float64).reshape(-1)
    nan = np.isnan(e)
    if not np.array_equal(nan, np.isnan(g)):
        return "NaN in different places"
    inf = np.isinf(e)
    if not np.array_equal(e[inf], g[inf]) or not np.array_equal(inf, np.isinf(g)):
        return "infinities differ"
    ok = ~(nan | inf)
    bad = np.abs(g[ok] - e[ok]) > atol + rtol * np.abs(e[ok])
    if bad.any():
        return f"{int(bad.sum())} of {bad.size} values outside rtol {rtol} atol {atol}"
    return None


def run_onnxruntime(ort, case, model_bytes: bytes) -> str:
    try:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 4
        sess = ort.InferenceSession(model_bytes, opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - any load failure is a refusal
        return "refused: " + str(e).splitlines()[0][:200]
    names = [i.name for i in sess.get_inputs()]
    for inputs, outputs in case.data_sets:
        try:
            feed = dict(zip(names, inputs))
            got = sess.run(None, feed)
        except Exception as e:  # noqa: BLE001
            return "refused: " + str(e).splitlines()[0][:200]
        if len(got) != len(outputs):
            return f"wrong: {len(got)} outputs, expected {len(outputs)}"
        for i, (exp, g) in enumerate(zip(outputs, got)):
            if not isinstance(exp, np.ndarray) or exp.dtype.kind not in NPY_KINDS | {"c"}:
                try:
                    if not np.array_equal(np.asarray(exp, dtype=object), np.asarray(g, dtype=object)):
                        return f"wrong: output {i} differs"
                except Exception:  # noqa: BLE001
                    return f"wrong: output {i} not comparable"
                continue
            why = same(exp, g, case.rtol, case.atol)
            if why:
                return f"wrong: output {i}: {why}"
    return "pass"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", help="folder to write (replaced)")
    parser.add_argument("--onnxruntime", action="store_true", help="also run each case through onnxruntime")
    args = parser.parse_args()

    import onnx
    from onnx.backend.test.case.node import collect_testcases

    ort = None
    if args.onnxruntime:
        try:
            import onnxruntime as ort  # type: ignore[no-redef]
        except ImportError:
            print("onnx_node_cases: --onnxruntime given but onnxruntime is not installed", file=sys.stderr)
            return 2

    start = time.time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with np.errstate(all="ignore"):
            cases = collect_testcases()
    if not cases:
        print("onnx_node_cases: collect_testcases() returned no cases", file=sys.stderr)
        return 1

    if os.path.isdir(args.out):
        shutil.rmtree(args.out)
    os.makedirs(args.out)
    manifest = []
    seen: set[str] = set()
    for case in cases:
        if case.name in seen:
            continue
        seen.add(case.name)
        model = case.model
        ops: set[str] = set()
        op_types(model.graph, ops)
        init = {t.name for t in model.graph.initializer}
        inputs = [i.name for i in model.graph.input if i.name not in init]
        outputs = [o.name for o in model.graph.output]
        skip = None
        case.data_sets = [([plain(v) for v in ins], [plain(v) for v in outs]) for ins, outs in case.data_sets]
        for k, (ins, outs) in enumerate(case.data_sets):
            for i, v in enumerate(ins):
                skip = skip or array_problem(v, f"input {i}")
            for i, v in enumerate(outs):
                skip = skip or array_problem(v, f"output {i}")
        entry = {
            "name": case.name,
            "rtol": float(case.rtol),
            "atol": float(case.atol),
            "ops": sorted(ops),
            "opset": {o.domain or "ai.onnx": o.version for o in model.opset_import},
            "inputs": inputs,
            "outputs": outputs,
            "data_sets": len(case.data_sets),
            "skip": skip,
        }
        model_bytes = model.SerializeToString()
        folder = os.path.join(args.out, case.name)
        os.makedirs(folder)
        with open(os.path.join(folder, "model.onnx"), "wb") as f:
            f.write(model_bytes)
        if skip is None:
            for k, (ins, outs) in enumerate(case.data_sets):
                d = os.path.join(folder, str(k))
                os.makedirs(d)
                for i, v in enumerate(ins):
                    np.save(os.path.join(d, f"input_{i}.npy"), np.ascontiguousarray(v), allow_pickle=False)
                for i, v in enumerate(outs):
                    np.save(os.path.join(d, f"output_{i}.npy"), np.ascontiguousarray(v), allow_pickle=False)
        if ort is not None:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore")
                entry["onnxruntime"] = run_onnxruntime(ort, case, model_bytes)
        manifest.append(entry)

    # The op a case tests: its one op, or, for a function expansion
    # (`..._expanded`, several ops), the op of the case it expands.
    single = {e["name"]: e["ops"][0] for e in manifest if len(e["ops"]) == 1}
    for e in manifest:
        base = e["name"].split("_expanded")[0]
        e["op"] = single.get(base) or main_op(e["ops"])

    meta = {
        "onnx": onnx.__version__,
        "onnxruntime": ort.__version__ if ort is not None else None,
        "numpy": np.__version__,
        "cases": manifest,
    }
    with open(os.path.join(args.out, "manifest.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print(
        f"onnx_node_cases: {len(manifest)} cases of onnx {onnx.__version__} in {args.out}"
        f" ({time.time() - start:.1f} s)",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
