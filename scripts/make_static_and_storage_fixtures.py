#!/usr/bin/env python3
"""Generate the static-batch ONNX and bad-storage fixtures under
``tests/fixtures/checkpoints/`` (run BY HAND, outputs committed):

    /tmp/venv-sb3/bin/pip install onnx   # beside the packages of make_checkpoint_fixtures.py
    /tmp/venv-sb3/bin/python scripts/make_static_and_storage_fixtures.py

``static_b8.onnx``: an MLP exported by torch.onnx's TorchScript exporter
with a fixed batch of 8 (no dynamic_axes), ``static_b8.states.npy`` (20
rows, not a multiple of 8) and ``static_b8.q.npy`` (PyTorch's Q-values).

``storage/``: ``cleanrl_dqn_cartpole.cleanrl_model`` rewritten so that a
storage does not hold what its pickle declares: ``half.pt`` (storage 0's
entry cut to half its bytes), ``removed.pt`` (the entry gone), ``longer.pt``
(4 bytes appended), ``huge.pt`` (storage 0 declared as 2^40 elements).
"""

from __future__ import annotations

import pickletools
import zipfile
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

OUT = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "checkpoints"


def rewrite(src: Path, dst: Path, edit) -> None:
    z = zipfile.ZipFile(src)
    entries = {i.filename: z.read(i.filename) for i in z.infolist()}
    entries = edit(entries)
    with zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED) as out:
        for name, data in entries.items():
            out.writestr(name, data)


def storage0(entries: dict) -> str:
    return next(n for n in entries if n.endswith("/data/0"))


def declare_huge(entries: dict) -> dict:
    pkl_name = next(n for n in entries if n.endswith("data.pkl"))
    pkl = entries[pkl_name]
    # The persistent id ('storage', FloatStorage, '0', 'cpu', numel): the int
    # after the first 'cpu' string is storage 0's element count.
    ops = list(pickletools.genops(pkl))
    for i, (op, arg, pos) in enumerate(ops):
        if op.name == "BINUNICODE" and arg == "cpu":
            j = i + 1
            while "PUT" in ops[j][0].name:  # the memo entry of 'cpu'
                j += 1
            npos, end = ops[j][2], ops[j + 1][2]
            huge = b"\x8a\x06" + (1 << 40).to_bytes(6, "little")
            entries[pkl_name] = pkl[:npos] + huge + pkl[end:]
            return entries
    raise SystemExit("no storage id found")


def main() -> None:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 16), nn.ReLU(), nn.Linear(16, 3))
    torch.onnx.export(net, torch.zeros(8, 4), OUT / "static_b8.onnx", dynamo=False,
                      input_names=["obs"], output_names=["q"])
    states = np.random.default_rng(2).uniform(-1, 1, (20, 4)).astype(np.float32)
    with torch.no_grad():
        q = net(torch.as_tensor(states)).numpy()
    np.save(OUT / "static_b8.states.npy", states)
    np.save(OUT / "static_b8.q.npy", q)

    src = OUT / "cleanrl_dqn_cartpole.cleanrl_model"
    bad = OUT / "storage"
    bad.mkdir(exist_ok=True)

    def half(e):
        k = storage0(e)
        e[k] = e[k][: len(e[k]) // 2]
        return e

    def removed(e):
        del e[storage0(e)]
        return e

    def longer(e):
        k = storage0(e)
        e[k] = e[k] + b"\0\0\0\0"
        return e

    rewrite(src, bad / "half.pt", half)
    rewrite(src, bad / "removed.pt", removed)
    rewrite(src, bad / "longer.pt", longer)
    rewrite(src, bad / "huge.pt", declare_huge)


if __name__ == "__main__":
    main()
