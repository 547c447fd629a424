#!/usr/bin/env python3
"""Export a PyTorch Q-network to ONNX for ``legible``, and check the export.

For users who have PyTorch and the network's Python class. (Without them,
``legible convert model.pt`` turns the weights into safetensors.) Example,
the shipped CartPole network, from the repository root:

    python scripts/export_onnx.py --module scripts/train_cartpole.py:QNetwork \\
        --weights models/cartpole/cartpole.pt --input-shape 4 --out cartpole.onnx

What it does:

1. imports the class (``pkg.module:Class``, or ``path/to/file.py:Class``) and
   builds it with ``--init-kwargs`` (a JSON object);
2. loads the weights: a ``torch.save`` file (read with ``weights_only=True``,
   so no pickled code runs) or a ``.safetensors`` file. The state dict is
   found as ``legible convert`` finds it: ``--key a.b`` if given, else the
   top level, else the one dict of tensors in the checkpoint (preferring
   ``state_dict``, ``model``, ``q_network``, ... and never optimizer state);
3. exports with ``torch.onnx.export``: input ``obs`` ``[batch, *input_shape]``,
   output ``q``, axis 0 dynamic and named ``batch``; the TorchScript exporter
   at ``--opset`` (default 17), or with ``--dynamo`` the torch.export one;
4. runs the export with onnxruntime on random inputs at batch 1 and 7 and
   compares with PyTorch: prints the max abs difference, exits 1 above
   ``--tolerance`` (1e-4);
5. prints the ``legible`` commands that run it.

Needs torch, onnx and onnxruntime (``--dynamo`` also needs onnxscript).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import sys
import warnings
from pathlib import Path

import numpy as np

PREFERRED_KEYS = ["state_dict", "model_state_dict", "model", "q_network", "qnetwork", "q_net", "policy",
                  "policy_state_dict", "network", "net", "params", "weights"]
BATCHES = (1, 7)


def fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    sys.exit(1)


def import_class(spec: str):
    if ":" not in spec:
        fail(f"--module '{spec}': expected MODULE:CLASS (my_pkg.nets:QNet or path/to/nets.py:QNet)")
    module_name, class_name = spec.rsplit(":", 1)
    if module_name.endswith(".py") or "/" in module_name:
        path = Path(module_name).resolve()
        if not path.is_file():
            fail(f"--module: no file {path}")
        sys.path.insert(0, str(path.parent))
        mod_spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(mod_spec)
        sys.modules[path.stem] = module
        mod_spec.loader.exec_module(module)
    else:
        sys.path.insert(0, str(Path.cwd()))
        module = importlib.import_module(module_name)
    cls = module
    for part in class_name.split("."):
        if not hasattr(cls, part):
            fail(f"--module: {module_name} has no attribute '{class_name}'")
        cls = getattr(cls, part)
    return cls


def is_state_dict(d, torch) -> bool:
    """A flat dict of tensors, as legible convert defines it."""
    return (isinstance(d, dict) and any(isinstance(v, torch.Tensor) for v in d.values())
            and not any(isinstance(v, dict) for v in d.values()))


def is_training_state(path: list) -> bool:
    for k in path:
        if not isinstance(k, str):
            return True
        k = k.lower()
        if k.startswith("optim") or "optimizer" in k or "scheduler" in k or "scaler" in k:
            return True
    return False


def find_state_dicts(obj, torch, path=(), depth=0):
    if not isinstance(obj, dict):
        return []
    if is_state_dict(obj, torch):
        return [list(path)]
    if depth >= 6:
        return []
    found = []
    for k, v in obj.items():
        if isinstance(v, dict):
            found += find_state_dicts(v, torch, (*path, k), depth + 1)
    return found


def resolve(obj, key: str):
    cur, rest, walked = obj, key, ""
    while rest:
        if not isinstance(cur, dict):
            fail(f"--key: '{walked or 'the top level'}' is a {type(cur).__name__}, not a dict")
        matches = [k for k in cur if isinstance(k, str) and (rest == k or rest.startswith(k + "."))]
        if not matches:
            fail(f"--key: no key '{rest}' {'under ' + repr(walked) if walked else 'at the top level'}; "
                 f"keys found: {', '.join(sorted(map(str, cur)))}")
        k = max(matches, key=len)
        cur, rest, walked = cur[k], rest[len(k):].lstrip("."), f"{walked}.{k}" if walked else k
    return cur


def select_state_dict(obj, key: str | None, torch) -> dict:
    if key is not None:
        sd = resolve(obj, key)
    elif is_state_dict(obj, torch):
        return obj
    else:
        if not isinstance(obj, dict):
            fail(f"the weights file holds a {type(obj).__name__}, not a dict of tensors")
        found = [p for p in find_state_dicts(obj, torch) if not is_training_state(p)]
        if not found:
            fail(f"no state dict found; top-level keys: {', '.join(sorted(map(str, obj)))}")
        n = len(PREFERRED_KEYS)
        ranks = [[PREFERRED_KEYS.index(k) if k in PREFERRED_KEYS else n for k in p] for p in found]
        best = min(range(len(found)), key=lambda i: ranks[i])
        unique = all(i == best or ranks[best] < r for i, r in enumerate(ranks))
        names = ", ".join(repr(".".join(map(str, p))) for p in sorted(found, key=str))
        if len(found) > 1 and (not unique or all(r == n for r in ranks[best])):
            fail(f"{len(found)} state dicts found: {names}; choose one with --key")
        key = ".".join(map(str, found[best]))
        print(f"note: using the state dict under '{key}'" + (f" (found: {names})" if len(found) > 1 else ""),
              file=sys.stderr)
        sd = resolve(obj, key)
    if not isinstance(sd, dict):
        fail(f"--key '{key}' is a {type(sd).__name__}, not a dict of tensors")
    flat = {}

    def flatten(d, prefix):
        for k, v in d.items():
            name = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, torch.Tensor):
                flat[name] = v
            elif isinstance(v, dict):
                flatten(v, name)
    flatten(sd, "")
    if not flat:
        fail(f"no tensors under '{key}'")
    return flat


def load_weights(path: Path, key: str | None, torch) -> dict:
    if not path.is_file():
        fail(f"--weights: no file {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file
        obj = load_file(str(path))
    else:
        try:
            obj = torch.load(str(path), map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - report any unpickling refusal as is
            fail(f"--weights: torch.load(weights_only=True) refused {path}: {e}")
    return select_state_dict(obj, key, torch)


def random_input(batch: int, shape: list[int], dtype: str, int_high: int, rng) -> np.ndarray:
    if dtype == "int64":
        return rng.integers(0, int_high, size=(batch, *shape), dtype=np.int64)
    return rng.standard_normal((batch, *shape)).astype(np.float32)


def export(model, example, out: Path, opset: int, dynamo: bool, torch) -> None:
    if dynamo:
        batch = torch.export.Dim("batch", min=1)
        program = torch.onnx.export(model, (example,), dynamo=True, opset_version=opset,
                                    input_names=["obs"], output_names=["q"], dynamic_shapes=({0: batch},))
        program.save(str(out))
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(model, (example,), str(out), dynamo=False, opset_version=opset,
                              input_names=["obs"], output_names=["q"],
                              dynamic_axes={"obs": {0: "batch"}, "q": {0: "batch"}})


def parse_shape(values: list[str]) -> list[int]:
    dims = [d for v in values for d in v.replace(",", " ").split()]
    try:
        shape = [int(d) for d in dims]
    except ValueError:
        fail(f"--input-shape {' '.join(values)}: expected integers, e.g. --input-shape 4 or 4,84,84")
    if not shape or any(d <= 0 for d in shape):
        fail(f"--input-shape {' '.join(values)}: expected positive sizes")
    return shape


def main() -> None:
    p = argparse.ArgumentParser(
        description="Export a PyTorch Q-network to ONNX (input 'obs' [batch, ...], output 'q', dynamic "
                    "batch axis 'batch'), check it against PyTorch with onnxruntime at batch 1 and 7, "
                    "and print the legible command that runs it.",
        epilog="Example: python scripts/export_onnx.py --module scripts/train_cartpole.py:QNetwork "
               "--weights models/cartpole/cartpole.pt --input-shape 4 --out cartpole.onnx")
    p.add_argument("--module", required=True, metavar="MODULE:CLASS",
                   help="the network class: my_pkg.my_module:MyQNet, or path/to/file.py:MyQNet")
    p.add_argument("--weights", required=True, type=Path,
                   help="torch.save file (state dict or checkpoint; loaded with weights_only=True) "
                        "or .safetensors")
    p.add_argument("--key", help="dotted key of the state dict in a checkpoint (model, policy.q_net); "
                                 "default: found as legible convert finds it")
    p.add_argument("--init-kwargs", default="{}", metavar="JSON",
                   help="keyword arguments for the class, as a JSON object (default: {})")
    p.add_argument("--input-shape", required=True, nargs="+", metavar="DIM",
                   help="one observation's shape, without the batch axis: 4, or 4 84 84, or 4,84,84")
    p.add_argument("--input-dtype", choices=["float32", "int64"], default="float32",
                   help="observation dtype (default float32; int64 for index/embedding inputs)")
    p.add_argument("--int-high", type=int, default=2,
                   help="int64 check inputs are drawn from [0, INT_HIGH) (default 2)")
    p.add_argument("--out", required=True, type=Path, help="ONNX file to write")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    p.add_argument("--dynamo", action="store_true",
                   help="use the torch.export-based exporter instead of the TorchScript one")
    p.add_argument("--tolerance", type=float, default=1e-4,
                   help="largest max abs difference from PyTorch accepted (default 1e-4)")
    p.add_argument("--no-strict", action="store_true",
                   help="load_state_dict(strict=False): allow missing or unexpected keys")
    p.add_argument("--write-sample", action="store_true",
                   help="also write OUT.obs.npy (the batch-7 check input) and OUT.q.npy (PyTorch's Q)")
    args = p.parse_args()

    import torch  # after argparse, so that --help works without torch

    try:
        kwargs = json.loads(args.init_kwargs)
    except json.JSONDecodeError as e:
        fail(f"--init-kwargs is not JSON: {e}")
    if not isinstance(kwargs, dict):
        fail("--init-kwargs must be a JSON object")
    shape = parse_shape(args.input_shape)
    cls = import_class(args.module)
    model = cls(**kwargs)
    sd = load_weights(args.weights, args.key, torch)
    try:
        result = model.load_state_dict(sd, strict=not args.no_strict)
    except RuntimeError as e:
        fail(f"the weights do not fit {args.module}({args.init_kwargs}): {e}")
    if args.no_strict and (result.missing_keys or result.unexpected_keys):
        print(f"note: missing keys {result.missing_keys}, unexpected keys {result.unexpected_keys}",
              file=sys.stderr)
    model.eval()

    rng = np.random.default_rng(0)
    # Batch 2 for tracing: torch.export specialises a dimension of size 1.
    example = torch.from_numpy(random_input(2, shape, args.input_dtype, args.int_high, rng))
    with torch.no_grad():
        y = model(example)
    if not isinstance(y, torch.Tensor):
        fail(f"the network returns {type(y).__name__}; legible serves one output tensor 'q'")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    export(model, example, args.out, args.opset, args.dynamo, torch)

    import onnxruntime as ort
    sess = ort.InferenceSession(str(args.out), providers=["CPUExecutionProvider"])
    worst = 0.0
    for batch in BATCHES:
        x = random_input(batch, shape, args.input_dtype, args.int_high, rng)
        with torch.no_grad():
            want = model(torch.from_numpy(x)).numpy()
        (got,) = sess.run(["q"], {"obs": x})
        if got.shape != want.shape:
            fail(f"batch {batch}: onnxruntime gives shape {got.shape}, PyTorch {want.shape}")
        diff = float(np.max(np.abs(got.astype(np.float64) - want))) if want.size else 0.0
        worst = max(worst, diff)
        print(f"batch {batch}: obs {list(x.shape)} -> q {list(got.shape)}, max abs diff {diff:.3e}")
    if worst > args.tolerance:
        fail(f"the export differs from PyTorch by {worst:.3e} > {args.tolerance:g}")
    exporter = "torch.export (dynamo)" if args.dynamo else "TorchScript"
    print(f"wrote {args.out} ({exporter} exporter, opset {args.opset}); matches PyTorch within {args.tolerance:g}")

    states = "STATES.npy"
    if args.write_sample:
        states = str(args.out.with_suffix(".obs.npy"))
        np.save(states, x)
        np.save(args.out.with_suffix(".q.npy"), want)
        print(f"wrote {states} and {args.out.with_suffix('.q.npy')} (batch 7 input and PyTorch's Q)")
    print("run it with:")
    print(f"  legible inspect {args.out}")
    print(f"  legible qvalues {args.out} --input {states} --output q.npy")


if __name__ == "__main__":
    main()
