#!/usr/bin/env python3
"""Generate the PyTorch checkpoint fixtures under ``tests/fixtures/pytorch/``.

Run BY HAND (never from cargo or CI); the outputs are committed, so
``cargo test --test convert`` needs no Python:

    /work/venv/bin/python scripts/make_pytorch_fixtures.py

Each ``NAME.pt`` that ``legible convert`` must read has a reference
``NAME.safetensors`` written by PyTorch's own ``safetensors.torch.save_file``
from the tensors ``torch.load`` returns (made contiguous), which the Rust
tests compare exactly. The files it must refuse have no reference; the test
checks the error text. ``manifest.json`` lists every file with what it holds.

The malicious fixtures pickle an object whose ``__reduce__`` returns
``(os.system, ("touch /tmp/pwned_legible",))``. Pickling never calls it;
this script never unpickles them (and neither does anything else here).
"""

from __future__ import annotations

import io
import json
import os
import pickle
import zipfile
from pathlib import Path

import torch
import torch.nn as nn
from safetensors.torch import save_file

REPO_ROOT = Path(__file__).resolve().parent.parent
OUT = REPO_ROOT / "tests" / "fixtures" / "pytorch"
PWNED = "/tmp/pwned_legible"


class QNetwork(nn.Module):
    """CleanRL's DQN QNetwork (``dqn.py``), smaller hidden sizes to keep the fixture tiny."""

    def __init__(self, obs_dim: int = 4, n_actions: int = 2, h1: int = 16, h2: int = 8) -> None:
        super().__init__()
        self.network = nn.Sequential(
            nn.Linear(obs_dim, h1), nn.ReLU(), nn.Linear(h1, h2), nn.ReLU(), nn.Linear(h2, n_actions)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x)


class Evil:
    """Unpickling this would run a shell command. Nothing here unpickles it."""

    def __reduce__(self):
        return (os.system, (f"touch {PWNED}",))


manifest: dict[str, str] = {}


def reference(name: str, tensors: dict[str, torch.Tensor]) -> None:
    save_file({k: v.detach().contiguous().clone() for k, v in tensors.items()}, OUT / f"{name}.safetensors")


def save(name: str, obj, what: str, ref: dict[str, torch.Tensor] | None = None, **kw) -> Path:
    """torch.save `obj`; with `ref`, check torch reads `ref` back and write it as NAME.safetensors."""
    path = OUT / f"{name}.pt"
    torch.save(obj, path, **kw)
    manifest[path.name] = what
    if ref is not None:
        # Never for the malicious files: nothing here unpickles those.
        loaded = torch.load(path, weights_only=True)
        for k, v in ref.items():
            assert torch.equal(v, loaded[k]), (name, k)
        reference(name, ref)
    return path


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for f in OUT.iterdir():
        f.unlink()
    torch.manual_seed(0)
    sd = QNetwork().state_dict()
    target = QNetwork().state_dict()

    # 1. A plain CleanRL-style state dict (an OrderedDict with _metadata).
    save("qnet", sd, "torch.save(q_network.state_dict()): network.{0,2,4}.{weight,bias}", sd)

    # 2. A training checkpoint: the model under "model", plus Adam state.
    net = QNetwork()
    net.load_state_dict(sd)
    opt = torch.optim.Adam(net.parameters(), lr=2.5e-4)
    net(torch.randn(3, 4)).sum().backward()
    opt.step()
    net.load_state_dict(sd)  # keep the reference weights
    ckpt = {"model": net.state_dict(), "epoch": 3, "optimizer": opt.state_dict(),
            "args": {"env_id": "CartPole-v1", "lr": 2.5e-4}}
    # The checkpoints below hold `sd`: their reference is qnet.safetensors.
    save("checkpoint", ckpt, '{"model": sd, "epoch": 3, "optimizer": Adam state_dict, "args": {...}}')

    # 3. SB3-style nesting, and a DQN pair (online + target).
    save("nested", {"policy": {"q_net": sd}}, '{"policy": {"q_net": sd}}')
    save("dqn_pair", {"q_network": sd, "target_network": target, "global_step": 1000},
         '{"q_network": sd, "target_network": sd2, "global_step": 1000}')
    reference("dqn_target", target)
    # stable-baselines3's DQN: model.zip holds policy.pth, the policy's flat
    # state dict with the online and target nets side by side.
    layers = {k[len("network."):]: v for k, v in sd.items()}
    sb3 = {**{f"q_net.q_net.{k}": v for k, v in layers.items()},
           **{f"q_net_target.q_net.{k}": v for k, v in layers.items()}}
    save("sb3_policy", sb3, "SB3 DQN policy.pth: q_net.q_net.* and q_net_target.q_net.*")
    reference("sb3_q_net", {f"q_net.{k}": v for k, v in layers.items()})
    with zipfile.ZipFile(OUT / "sb3_model.zip", "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("data", json.dumps({"policy_class": "DQNPolicy"}))
        z.write(OUT / "sb3_policy.pt", "policy.pth")
        z.writestr("_stable_baselines3_version", "2.x")
    manifest["sb3_model.zip"] = "an SB3 model.zip (deflated) with policy.pth inside"
    save("no_candidate", {"actor": sd, "critic": target}, '{"actor": sd, "critic": sd2}: ambiguous, needs --key')

    # 4. dtypes: f16 (and its f32 cast), then every dtype legible reads.
    sd16 = {k: v.half() for k, v in sd.items()}
    save("f16", sd16, "the QNetwork state dict in float16", sd16)
    reference("f16_as_f32", {k: v.float() for k, v in sd16.items()})
    g = torch.Generator().manual_seed(1)
    dt = {
        "f32": torch.randn(3, 2, generator=g),
        "f64": torch.randn(2, 3, generator=g, dtype=torch.float64),
        "bf16": torch.randn(5, generator=g).bfloat16(),
        "f16": torch.randn(2, 2, generator=g).half(),
        "i64": torch.arange(-3, 3, dtype=torch.int64).reshape(2, 3),
        "i32": torch.tensor([1, -2, 2**31 - 1], dtype=torch.int32),
        "i16": torch.tensor([-7, 300], dtype=torch.int16),
        "i8": torch.tensor([-128, 127], dtype=torch.int8),
        "u8": torch.tensor([0, 255, 17], dtype=torch.uint8),
        "bool": torch.tensor([True, False, True]),
        "scalar": torch.tensor(2.5),
        "num_batches_tracked": torch.tensor(7),
        "empty": torch.zeros(0, 3),
    }
    save("dtypes", dt, "one tensor per dtype, a 0-d scalar, an empty tensor", dt)
    reference("dtypes_as_f32", {k: (v.float() if v.is_floating_point() else v) for k, v in dt.items()})

    # 5. Views: transposed (non-contiguous), slices sharing one storage,
    #    a strided slice, a broadcast (stride 0), chunks of a fused weight.
    base = torch.arange(24, dtype=torch.float32).reshape(4, 6) / 7
    fused = torch.randn(9, 4, generator=g)
    q, k, v = fused.chunk(3)
    views = {
        "transposed.weight": base.t(),
        "rows": base[1:3],
        "cols_step2": base[:, ::2],
        "element": base[3, 5],
        "broadcast": torch.randn(1, 3, generator=g).expand(4, 3),
        "attn.q": q, "attn.k": k, "attn.v": v,
        "permuted": torch.randn(2, 3, 4, generator=g).permute(2, 0, 1),
    }
    assert not views["transposed.weight"].is_contiguous()
    save("views", views, "non-contiguous views and tensors sharing storages", views)
    save("params", dict(QNetwork().named_parameters()), "dict(model.named_parameters()): nn.Parameter values")
    reference("params", dict(torch.load(OUT / "params.pt", weights_only=True)))

    # 6. Formats: legacy (non-zip) stream, and files legible must refuse.
    save("legacy", sd, "torch.save(sd, _use_new_zipfile_serialization=False)",
         _use_new_zipfile_serialization=False)
    assert all(torch.equal(v, torch.load(OUT / "legacy.pt", weights_only=True)[k]) for k, v in sd.items())
    save("protocol4", sd, "torch.save(sd, pickle_protocol=4): opcodes candle does not read", pickle_protocol=4)
    save("list_top", [sd["network.0.weight"], sd["network.0.bias"]], "a list of tensors at the top level")
    save("whole_module", QNetwork(), "torch.save(model): a whole pickled module")
    scripted = torch.jit.script(QNetwork(h1=4, h2=4))
    scripted.save(str(OUT / "torchscript.pt"))
    manifest["torchscript.pt"] = "torch.jit.save of the QNetwork: a TorchScript archive"

    # 7. Malicious: os.system inside a state dict, beside it, at the top level, in a legacy file.
    evil_sd = {"network.0.weight": sd["network.0.weight"], "evil": Evil()}
    save("malicious", evil_sd, "a state dict with an os.system __reduce__ value (never run)")
    save("malicious_outside", {"model": sd, "hook": Evil()}, "os.system next to the state dict: ignored")
    save("malicious_top", Evil(), "an os.system __reduce__ object at the top level")
    save("malicious_legacy", {"model": evil_sd}, "legacy format, os.system under model",
         _use_new_zipfile_serialization=False)
    (OUT / "malicious.pkl").write_bytes(pickle.dumps(Evil(), protocol=2))
    manifest["malicious.pkl"] = "pickle.dumps(Evil(), protocol=2): a plain pickle, not torch.save"

    # 8. Broken files.
    whole = (OUT / "qnet.pt").read_bytes()
    (OUT / "truncated.pt").write_bytes(whole[: len(whole) // 2])
    manifest["truncated.pt"] = "the first half of qnet.pt"
    legacy = (OUT / "legacy.pt").read_bytes()
    (OUT / "truncated_legacy.pt").write_bytes(legacy[:-100])
    manifest["truncated_legacy.pt"] = "legacy.pt without its last 100 bytes"
    (OUT / "not_pickle.pt").write_bytes(b"this is not a pytorch checkpoint\n")
    manifest["not_pickle.pt"] = "a text file"
    # A zip whose storage entry is shorter than its tensors need.
    buf = io.BytesIO()
    with zipfile.ZipFile(OUT / "qnet.pt") as src, zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            data = src.read(info.filename)
            if info.filename.endswith("/data/0"):
                data = data[:-4]
            dst.writestr(info.filename, data)
    (OUT / "short_storage.pt").write_bytes(buf.getvalue())
    manifest["short_storage.pt"] = "qnet.pt with 4 bytes cut from storage 0"

    (OUT / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    assert not Path(PWNED).exists(), "nothing may run the payload"
    total = sum(f.stat().st_size for f in OUT.iterdir())
    print(f"{len(list(OUT.iterdir()))} files, {total} bytes in {OUT}")
    assert total < 1_000_000


if __name__ == "__main__":
    main()
