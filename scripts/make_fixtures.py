#!/usr/bin/env python3
"""Generate the ONNX test fixtures under ``tests/fixtures/onnx/``.

This script is run BY HAND (never from cargo, build.rs or CI). Its outputs are
committed to the repository, so the Rust crate builds and tests without Python.

Setup (any recent Python 3):

    python -m venv /work/venv
    /work/venv/bin/pip install torch onnx onnxruntime onnxscript numpy safetensors stable-baselines3

(CPU-only torch is enough; nothing here uses a GPU.) Then, from the repo root:

    /work/venv/bin/python scripts/make_fixtures.py

What it writes (the whole ``tests/fixtures/onnx`` directory is regenerated):

* ``<net>/legacy.onnx``       TorchScript exporter (dynamo=False), opset 17,
                              weights embedded in the file.
* ``<net>/dynamo.onnx``       torch.export based exporter (dynamo=True), the
  ``<net>/dynamo.onnx.data``  default opset of this torch, weights as external
                              data (tensors < 256 bytes stay inline; that is
                              onnx_ir's threshold, so both paths get exercised).
* ``<net>/input_b{1,5}.npy``     inputs for batch 1 and batch 5.
* ``<net>/expected_b{1,5}.npy``  PyTorch outputs (float32) for those inputs.
* ``<net>/state_dict.safetensors`` the same weights as a PyTorch state dict
                              (f32), with the key names the library that
                              trains such a net writes (see
                              ``safetensors_state_dict``); read by
                              ``legible::models`` and ``tests/models_parity.rs``.
* ``manifest.json``           one entry per network.
* ``ops/<case>.onnx`` + ``ops/<case>.npz`` + ``ops/cases.json``: tiny models
  built with onnx.helper that pin op semantics; the .npz holds the inputs under
  their graph input names and the onnxruntime outputs as ``expected_<name>``.

Every exported model is checked against PyTorch with onnxruntime (max abs diff
< 1e-4) before the script finishes; any mismatch aborts with an error.
"""

from __future__ import annotations

import collections
import json
import shutil
import warnings
import zlib
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
import torch.nn as nn
from onnx import TensorProto, helper, numpy_helper

REPO_ROOT = Path(__file__).resolve().parent.parent
OUT_DIR = REPO_ROOT / "tests" / "fixtures" / "onnx"
OPS_DIR = OUT_DIR / "ops"

LEGACY_OPSET = 17
TOLERANCE = 1e-4
BASE_SEED = 1234


# --------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------


class CartPoleQNetwork(nn.Module):
    """CleanRL dqn.py QNetwork for CartPole-v1 (obs 4, 2 actions)."""

    def __init__(self) -> None:
        super().__init__()
        self.network = nn.Sequential(
            nn.Linear(4, 120),
            nn.ReLU(),
            nn.Linear(120, 84),
            nn.ReLU(),
            nn.Linear(84, 2),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x)


class NatureCNN(nn.Module):
    """Atari DQN (Mnih et al. 2015). Input [B,4,84,84] in 0..255."""

    def __init__(self, n_actions: int = 6) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(4, 32, kernel_size=8, stride=4)
        self.conv2 = nn.Conv2d(32, 64, kernel_size=4, stride=2)
        self.conv3 = nn.Conv2d(64, 64, kernel_size=3, stride=1)
        self.fc = nn.Linear(64 * 7 * 7, 512)
        self.out = nn.Linear(512, n_actions)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x / 255.0
        x = torch.relu(self.conv1(x))
        x = torch.relu(self.conv2(x))
        x = torch.relu(self.conv3(x))
        x = x.view(x.size(0), -1)  # legacy export: Shape/Gather/Unsqueeze/Concat/Reshape
        x = torch.relu(self.fc(x))
        return self.out(x)


class DuelingQNetwork(nn.Module):
    """Dueling head: Q = V + A - mean(A)."""

    def __init__(self, obs_dim: int = 6, hidden: int = 64, n_actions: int = 3) -> None:
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU())
        self.value = nn.Linear(hidden, 1)
        self.advantage = nn.Linear(hidden, n_actions)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.trunk(x)
        v = self.value(h)
        a = self.advantage(h)
        return v + a - a.mean(dim=1, keepdim=True)


class TunnelEmbedNet(nn.Module):
    """Embedding + shared-conv Q-net in the style of the tunnel network of
    "Policy Regularization for Legible Behavior".

    Input: int64 [B, 3, 12, 20], three 12x20 binary matrices (values 0/1).
    Cell (i, j) of matrix k is embedded as c_ij = w_i + s_j + t^k_{x_kij}
    (row embedding, column embedding, per-matrix type embedding). A shared
    conv net phi is applied to each matrix, the results are flattened and
    concatenated, and the MLP psi outputs 3 Q-values.
    """

    N_MATRICES = 3
    ROWS = 12
    COLS = 20
    EMB = 16

    def __init__(self, n_actions: int = 3) -> None:
        super().__init__()
        self.row_emb = nn.Embedding(self.ROWS, self.EMB)
        self.col_emb = nn.Embedding(self.COLS, self.EMB)
        self.type_emb = nn.ModuleList(nn.Embedding(2, self.EMB) for _ in range(self.N_MATRICES))
        # Index grids for the row/column lookups: [12, 20] int64 each.
        rows = torch.arange(self.ROWS).unsqueeze(1).expand(self.ROWS, self.COLS).contiguous()
        cols = torch.arange(self.COLS).unsqueeze(0).expand(self.ROWS, self.COLS).contiguous()
        self.register_buffer("row_idx", rows, persistent=False)
        self.register_buffer("col_idx", cols, persistent=False)
        self.phi = nn.Sequential(
            nn.Conv2d(self.EMB, 16, kernel_size=3, padding=1),
            nn.ReLU(),
            nn.Conv2d(16, 8, kernel_size=3, stride=2, padding=1),
            nn.ReLU(),
        )
        phi_out = 8 * 6 * 10
        self.psi = nn.Sequential(
            nn.Linear(self.N_MATRICES * phi_out, 64),
            nn.ReLU(),
            nn.Linear(64, 32),
            nn.ReLU(),
            nn.Linear(32, n_actions),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pos = self.row_emb(self.row_idx) + self.col_emb(self.col_idx)  # [12, 20, E]
        feats = []
        for k in range(self.N_MATRICES):
            t = self.type_emb[k](x[:, k])  # Gather with [B, 12, 20] indices -> [B, 12, 20, E]
            c = (t + pos).permute(0, 3, 1, 2)  # [B, E, 12, 20]
            feats.append(torch.flatten(self.phi(c), 1))
        return self.psi(torch.cat(feats, dim=1))


class MultiHeadQNetwork(nn.Module):
    """Trunk + C=4 heads of 2 actions, output [B, 4, 2]."""

    HEADS = 4
    ACTIONS = 2

    def __init__(self, obs_dim: int = 4, hidden: int = 64) -> None:
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU())
        self.heads = nn.Linear(hidden, self.HEADS * self.ACTIONS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.heads(self.trunk(x)).reshape(-1, self.HEADS, self.ACTIONS)


def build_sb3_dqn() -> nn.Module:
    """The real SB3 DQN q_net for obs Box(8,) and Discrete(4) (net_arch [64, 64])."""
    import gymnasium as gym
    from gymnasium import spaces
    from stable_baselines3 import DQN

    class DummyEnv(gym.Env):
        observation_space = spaces.Box(-np.inf, np.inf, shape=(8,), dtype=np.float32)
        action_space = spaces.Discrete(4)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return np.zeros(8, dtype=np.float32), {}

        def step(self, action):
            return np.zeros(8, dtype=np.float32), 0.0, True, False, {}

    model = DQN("MlpPolicy", DummyEnv(), buffer_size=1, learning_starts=0, seed=BASE_SEED, device="cpu")
    return model.q_net


# name -> (builder, input kind, per-sample input shape)
NETWORKS = {
    "cartpole_mlp": (CartPoleQNetwork, "float", (4,)),
    "sb3_dqn": (build_sb3_dqn, "float", (8,)),
    "nature_cnn": (NatureCNN, "pixels", (4, 84, 84)),
    "dueling": (DuelingQNetwork, "float", (6,)),
    "tunnel_embed": (TunnelEmbedNet, "binary_int64", (3, 12, 20)),
    "multihead": (MultiHeadQNetwork, "float", (4,)),
}


# --------------------------------------------------------------------------
# State dicts as safetensors
# --------------------------------------------------------------------------

# NatureCNN above names its layers conv1..out; CleanRL's dqn_atari.py
# QNetwork is the same network as one nn.Sequential (Conv, ReLU, Conv, ReLU,
# Conv, ReLU, Flatten, Linear, ReLU, Linear), so its keys are these indices.
NATURE_CNN_CLEANRL_KEYS = {
    "conv1": "network.0",
    "conv2": "network.2",
    "conv3": "network.4",
    "fc": "network.7",
    "out": "network.9",
}


def safetensors_state_dict(name: str, model: nn.Module) -> dict[str, torch.Tensor]:
    """The state dict written as ``<net>/state_dict.safetensors``.

    Key names are what the library that trains such a network writes:
    CleanRL's ``network.N`` for the Nature CNN (renamed from NatureCNN's
    attribute names, same tensors); for SB3's DQN the whole policy's state
    dict, ``q_net.*`` and ``q_net_target.*`` (at construction DQNPolicy
    loads q_net_target from q_net, so both hold q_net's weights); every
    other net as its own ``state_dict()``. Tensors are contiguous f32 copies.
    """
    sd = model.state_dict()
    if name == "nature_cnn":
        out = {}
        for key, value in sd.items():
            layer, param = key.split(".", 1)
            out[f"{NATURE_CNN_CLEANRL_KEYS[layer]}.{param}"] = value
        sd = out
    elif name == "sb3_dqn":
        sd = {f"{net}.{key}": value for net in ("q_net", "q_net_target") for key, value in sd.items()}
    return {key: value.detach().to(torch.float32).contiguous().clone() for key, value in sd.items()}


def write_state_dict(name: str, model: nn.Module, out: Path) -> Path:
    from safetensors.torch import save_file

    path = out / "state_dict.safetensors"
    save_file(safetensors_state_dict(name, model), str(path), metadata={"format": "pt"})
    return path


# --------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------


def make_input(kind: str, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    if kind == "float":
        return rng.standard_normal(shape).astype(np.float32)
    if kind == "pixels":
        return rng.integers(0, 256, size=shape).astype(np.float32)
    if kind == "binary_int64":
        return rng.integers(0, 2, size=shape).astype(np.int64)
    raise ValueError(kind)


def op_histogram(model: onnx.ModelProto) -> collections.Counter:
    """Count op types in the main graph, its subgraphs and local functions."""
    hist: collections.Counter = collections.Counter()

    def visit(graph: onnx.GraphProto) -> None:
        for node in graph.node:
            key = node.op_type if node.domain in ("", "ai.onnx") else f"{node.domain}::{node.op_type}"
            hist[key] += 1
            for attr in node.attribute:
                if attr.type == onnx.AttributeProto.GRAPH:
                    visit(attr.g)
                for g in attr.graphs:
                    visit(g)

    visit(model.graph)
    for fn in model.functions:
        for node in fn.node:
            hist[f"fn:{fn.name}/{node.op_type}"] += 1
    return hist


def default_opset(model: onnx.ModelProto) -> int:
    return next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))


def run_ort(path: Path, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(None, feeds)


def export_legacy(model: nn.Module, example: torch.Tensor, path: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (example,),
            str(path),
            dynamo=False,
            opset_version=LEGACY_OPSET,
            input_names=["obs"],
            output_names=["q"],
            dynamic_axes={"obs": {0: "batch"}, "q": {0: "batch"}},
        )


def export_dynamo(model: nn.Module, example: torch.Tensor, path: Path) -> None:
    batch = torch.export.Dim("batch", min=1, max=4096)
    program = torch.onnx.export(
        model,
        (example,),
        dynamo=True,
        input_names=["obs"],
        output_names=["q"],
        dynamic_shapes=({0: batch},),
        external_data=True,
    )
    program.save(str(path), external_data=True)

    data_path = path.with_name(path.name + ".data")
    if not data_path.is_file():
        raise RuntimeError(f"{data_path} was not written")
    proto = onnx.load(str(path), load_external_data=False)
    external = [
        t.name for t in proto.graph.initializer if t.data_location == TensorProto.EXTERNAL
    ]
    if not external:
        raise RuntimeError(f"{path}: no initializer uses external data")
    locations = {
        entry.value
        for t in proto.graph.initializer
        for entry in t.external_data
        if entry.key == "location"
    }
    if locations != {data_path.name}:
        raise RuntimeError(f"{path}: unexpected external data locations {locations}")


# --------------------------------------------------------------------------
# Network fixtures
# --------------------------------------------------------------------------


def make_network_fixture(index: int, name: str) -> dict:
    builder, kind, sample_shape = NETWORKS[name]
    seed = BASE_SEED + index
    torch.manual_seed(seed)
    model = builder().eval()
    rng = np.random.default_rng(seed)

    out = OUT_DIR / name
    out.mkdir(parents=True)

    inputs = {b: make_input(kind, (b, *sample_shape), rng) for b in (1, 5)}
    expected = {}
    with torch.no_grad():
        for b, x in inputs.items():
            expected[b] = model(torch.from_numpy(x)).numpy().astype(np.float32)
    for b in (1, 5):
        np.save(out / f"input_b{b}.npy", inputs[b])
        np.save(out / f"expected_b{b}.npy", expected[b])

    # Batch 2 as the tracing example so that neither exporter specialises on 1.
    example = torch.from_numpy(make_input(kind, (2, *sample_shape), rng))
    legacy_path = out / "legacy.onnx"
    dynamo_path = out / "dynamo.onnx"
    export_legacy(model, example, legacy_path)
    export_dynamo(model, example, dynamo_path)
    write_state_dict(name, model, out)

    print(f"\n=== {name} ===")
    opsets = {}
    for label, path in (("legacy", legacy_path), ("dynamo", dynamo_path)):
        proto = onnx.load(str(path))
        onnx.checker.check_model(proto)
        opsets[label] = default_opset(proto)
        imports = ", ".join(f"{o.domain or 'ai.onnx'}:{o.version}" for o in proto.opset_import)
        graph_in = [(i.name, [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim])
                    for i in proto.graph.input]
        graph_out = [(o.name, [d.dim_param or d.dim_value for d in o.type.tensor_type.shape.dim])
                     for o in proto.graph.output]
        print(f"[{label}] ir_version={proto.ir_version} opset_import=[{imports}] "
              f"inputs={graph_in} outputs={graph_out} initializers={len(proto.graph.initializer)}")
        hist = op_histogram(proto)
        print(f"[{label}] ops: " + ", ".join(f"{k}={v}" for k, v in sorted(hist.items())))
        for b in (1, 5):
            (got,) = run_ort(path, {"obs": inputs[b]})
            diff = float(np.max(np.abs(got - expected[b])))
            status = "ok" if got.shape == expected[b].shape and diff < TOLERANCE else "FAIL"
            print(f"[{label}] b{b}: shape={got.shape} max_abs_diff={diff:.3e} {status}")
            if status != "ok":
                raise RuntimeError(f"{name}/{label} b{b} mismatch: {got.shape} vs "
                                   f"{expected[b].shape}, diff {diff}")

    return {
        "name": name,
        "input_name": "obs",
        "input_dtype": str(inputs[1].dtype),
        "input_shape_b1": list(inputs[1].shape),
        "output_name": "q",
        "output_shape_b1": list(expected[1].shape),
        "dynamo_opset": opsets["dynamo"],
        "legacy_opset": opsets["legacy"],
        "params": int(sum(p.numel() for p in model.parameters())),
    }


# --------------------------------------------------------------------------
# Hand-built op cases
# --------------------------------------------------------------------------

F = TensorProto.FLOAT
I64 = TensorProto.INT64
NP_OF = {F: np.float32, I64: np.int64, TensorProto.BOOL: np.bool_}


class Case:
    """A tiny graph: nodes + typed inputs/outputs + constant initializers."""

    def __init__(self, name: str, description: str, opset: int, nodes, inputs, outputs,
                 initializers=None, feeds=None, reference=None, seed_key=None):
        self.name = name
        self.description = description
        self.opset = opset
        self.nodes = nodes
        self.inputs = inputs  # list of (name, elem_type, shape)
        self.outputs = outputs  # list of (name, elem_type, shape or None)
        self.initializers = initializers or {}  # name -> np.ndarray
        self.feeds = feeds or {}  # name -> np.ndarray (else random)
        self.reference = reference  # optional fn(feeds) -> list of numpy outputs
        # Cases sharing a seed_key get identical random inputs (paired comparisons).
        self.seed_key = seed_key or name


def const(**arrays) -> dict:
    return {k: np.asarray(v) for k, v in arrays.items()}


def i64(*values) -> np.ndarray:
    return np.array(values, dtype=np.int64)


def node(op, inputs, outputs, **attrs):
    return helper.make_node(op, inputs, outputs, **attrs)


def single(name, description, opset, op, in_shapes, out_name="y", attrs=None,
           initializers=None, extra_inputs=(), feeds=None, reference=None, out_type=F,
           in_types=None, seed_key=None):
    """Single-op case with float inputs x (or a, b, ...) plus optional constant inputs."""
    attrs = attrs or {}
    in_names = list(in_shapes)
    in_types = in_types or {}
    inputs = [(n, in_types.get(n, F), s) for n, s in in_shapes.items()]
    nodes = [node(op, in_names + list(extra_inputs), [out_name], **attrs)]
    return Case(name, description, opset, nodes, inputs, [(out_name, out_type, None)],
                initializers, feeds, reference, seed_key)


def softmax_np(x, axis):
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def same_pads_2d(size, kernel, stride, mode):
    """ONNX pads [h0, w0, h1, w1] for auto_pad SAME_UPPER / SAME_LOWER (dilation 1)."""
    begins, ends = [], []
    for n, k, s in zip(size, kernel, stride):
        out = -(-n // s)
        total = max((out - 1) * s + k - n, 0)
        small, big = total // 2, total - total // 2
        begin, end = (small, big) if mode == "SAME_UPPER" else (big, small)
        begins.append(begin)
        ends.append(end)
    return (*begins, *ends)


def conv_ref(x, w, b=None, strides=(1, 1), pads=(0, 0, 0, 0), dilations=(1, 1), group=1):
    """Independent torch reference for a 2-D ONNX Conv; pads = [h0, w0, h1, w1]."""
    xt = torch.nn.functional.pad(torch.from_numpy(x), (pads[1], pads[3], pads[0], pads[2]))
    bt = None if b is None else torch.from_numpy(b)
    y = torch.nn.functional.conv2d(xt, torch.from_numpy(w), bt, stride=tuple(strides),
                                   dilation=tuple(dilations), groups=group)
    return y.numpy()


def maxpool_ref(x, kernel, stride, pads=(0, 0, 0, 0), ceil_mode=False):
    """Torch reference for MaxPool; symmetric pads go through torch, others via -inf padding."""
    xt = torch.from_numpy(x)
    if pads[0] == pads[2] and pads[1] == pads[3]:
        y = torch.nn.functional.max_pool2d(xt, kernel, stride, padding=(pads[0], pads[1]),
                                           ceil_mode=ceil_mode)
    else:
        xt = torch.nn.functional.pad(xt, (pads[1], pads[3], pads[0], pads[2]), value=-np.inf)
        y = torch.nn.functional.max_pool2d(xt, kernel, stride, ceil_mode=ceil_mode)
    return y.numpy()


def avgpool_ref(x, kernel, stride, padding=0, ceil_mode=False, count_include_pad=True):
    """Torch reference for AveragePool with symmetric padding."""
    y = torch.nn.functional.avg_pool2d(torch.from_numpy(x), kernel, stride, padding=padding,
                                       ceil_mode=ceil_mode, count_include_pad=count_include_pad)
    return y.numpy()


def build_cases() -> list[Case]:
    c: list[Case] = []

    # ---- Gemm ----
    c.append(single("gemm_no_c", "Gemm with only A,B (no C): Y = A @ B", 13, "Gemm",
                    {"a": [3, 4], "b": [4, 5]},
                    reference=lambda f: [f["a"] @ f["b"]]))
    c.append(single("gemm_transa_no_c", "Gemm transA=1, no C: Y = A^T @ B", 13, "Gemm",
                    {"a": [4, 3], "b": [4, 5]}, attrs={"transA": 1},
                    reference=lambda f: [f["a"].T @ f["b"]]))
    c.append(single("gemm_transb_no_c", "Gemm transB=1, no C: Y = A @ B^T", 13, "Gemm",
                    {"a": [3, 4], "b": [5, 4]}, attrs={"transB": 1},
                    reference=lambda f: [f["a"] @ f["b"].T]))
    c.append(single("gemm_transa_transb_no_c", "Gemm transA=1 transB=1, no C", 13, "Gemm",
                    {"a": [4, 3], "b": [5, 4]}, attrs={"transA": 1, "transB": 1},
                    reference=lambda f: [f["a"].T @ f["b"].T]))
    c.append(single("gemm_alpha_beta_c_vector",
                    "Gemm alpha=0.5 beta=2.0 transB=1 with C [N] broadcast over rows", 13,
                    "Gemm", {"a": [3, 4], "b": [5, 4], "c": [5]},
                    attrs={"alpha": 0.5, "beta": 2.0, "transB": 1},
                    reference=lambda f: [0.5 * f["a"] @ f["b"].T + 2.0 * f["c"]]))
    c.append(single("gemm_alpha_beta_c_matrix", "Gemm alpha=-1.5 beta=0.25 with full C [M,N]",
                    13, "Gemm", {"a": [3, 4], "b": [4, 5], "c": [3, 5]},
                    attrs={"alpha": -1.5, "beta": 0.25},
                    reference=lambda f: [-1.5 * f["a"] @ f["b"] + 0.25 * f["c"]]))
    c.append(single("gemm_c_column", "Gemm with C [M,1] broadcast over columns", 13, "Gemm",
                    {"a": [3, 4], "b": [4, 5], "c": [3, 1]},
                    reference=lambda f: [f["a"] @ f["b"] + f["c"]]))

    # ---- Transpose / Flatten ----
    c.append(single("transpose_default_perm",
                    "Transpose with no perm on rank 4: reverses all axes [2,3,4,5]->[5,4,3,2]",
                    13, "Transpose", {"x": [2, 3, 4, 5]},
                    reference=lambda f: [f["x"].transpose(3, 2, 1, 0)]))
    c.append(single("transpose_perm", "Transpose perm=[0,2,3,1] (NCHW->NHWC)", 13, "Transpose",
                    {"x": [2, 3, 4, 5]}, attrs={"perm": [0, 2, 3, 1]},
                    reference=lambda f: [f["x"].transpose(0, 2, 3, 1)]))
    for axis, shape in ((-1, (24, 5)), (-2, (6, 20)), (0, (1, 120)), (1, (2, 60))):
        tag = f"neg{-axis}" if axis < 0 else str(axis)
        c.append(single(f"flatten_axis_{tag}",
                        f"Flatten axis={axis} on [2,3,4,5] -> {list(shape)}", 13, "Flatten",
                        {"x": [2, 3, 4, 5]}, attrs={"axis": axis},
                        reference=lambda f, s=shape: [f["x"].reshape(s)]))

    # ---- Conv ----
    for mode in ("SAME_UPPER", "SAME_LOWER"):
        c.append(single(f"conv_{mode.lower()}_s2",
                        f"Conv auto_pad={mode} stride 2, k3 on 8x7 (odd total pad on H)", 11,
                        "Conv", {"x": [1, 2, 8, 7], "w": [3, 2, 3, 3], "bias": [3]},
                        attrs={"auto_pad": mode, "strides": [2, 2]}, seed_key="conv_same_s2",
                        reference=lambda f, m=mode: [conv_ref(
                            f["x"], f["w"], f["bias"], strides=(2, 2),
                            pads=same_pads_2d((8, 7), (3, 3), (2, 2), m))]))
    c.append(single("conv_group_dilation", "Conv group=2 dilations=[2,2] pads=1 with bias", 11,
                    "Conv", {"x": [1, 4, 9, 9], "w": [6, 2, 3, 3], "bias": [6]},
                    attrs={"group": 2, "dilations": [2, 2], "pads": [1, 1, 1, 1]},
                    reference=lambda f: [conv_ref(f["x"], f["w"], f["bias"], pads=(1, 1, 1, 1),
                                                  dilations=(2, 2), group=2)]))
    c.append(single("conv_depthwise", "Depthwise Conv group=3 (=C), stride 2, asymmetric pads",
                    11, "Conv", {"x": [2, 3, 6, 6], "w": [3, 1, 3, 3]},
                    attrs={"group": 3, "strides": [2, 2], "pads": [0, 1, 1, 0]},
                    reference=lambda f: [conv_ref(f["x"], f["w"], strides=(2, 2),
                                                  pads=(0, 1, 1, 0), group=3)]))
    c.append(single("conv_valid_rect", "Conv 2x3 kernel stride (2,1), no padding, no bias", 11,
                    "Conv", {"x": [1, 2, 6, 5], "w": [4, 2, 2, 3]},
                    attrs={"strides": [2, 1]},
                    reference=lambda f: [conv_ref(f["x"], f["w"], strides=(2, 1))]))

    # ---- ReduceMean / ReduceSum ----
    c.append(single("reducemean_13_axes_attr_keepdims1", "ReduceMean opset 13 axes=[1] keepdims=1",
                    13, "ReduceMean", {"x": [2, 3, 4]}, attrs={"axes": [1], "keepdims": 1},
                    reference=lambda f: [f["x"].mean(axis=1, keepdims=True)]))
    c.append(single("reducemean_13_axes_attr_keepdims0",
                    "ReduceMean opset 13 axes=[-1,0] keepdims=0", 13, "ReduceMean",
                    {"x": [2, 3, 4]}, attrs={"axes": [-1, 0], "keepdims": 0},
                    reference=lambda f: [f["x"].mean(axis=(0, 2))]))
    c.append(single("reducemean_13_no_axes", "ReduceMean opset 13 without axes: all axes, keepdims=1",
                    13, "ReduceMean", {"x": [2, 3, 4]},
                    reference=lambda f: [f["x"].mean(keepdims=True)]))
    for kd in (1, 0):
        c.append(single(f"reducemean_18_axes_input_keepdims{kd}",
                        f"ReduceMean opset 18 axes as input [1], keepdims={kd}", 18,
                        "ReduceMean", {"x": [2, 3, 4]}, attrs={"keepdims": kd}, seed_key="reduce",
                        extra_inputs=["axes"], initializers=const(axes=i64(1)),
                        reference=lambda f, kd=kd: [f["x"].mean(axis=1, keepdims=bool(kd))]))
    c.append(single("reducemean_18_no_axes", "ReduceMean opset 18 with no axes input: reduce all",
                    18, "ReduceMean", {"x": [2, 3, 4]}, attrs={"keepdims": 0},
                    reference=lambda f: [np.array(f["x"].mean(), dtype=np.float32)]))
    c.append(single("reducemean_18_noop_empty_axes",
                    "ReduceMean opset 18 noop_with_empty_axes=1, empty axes input: identity", 18,
                    "ReduceMean", {"x": [2, 3, 4]}, attrs={"noop_with_empty_axes": 1},
                    extra_inputs=["axes"], initializers=const(axes=np.zeros([0], np.int64)),
                    reference=lambda f: [f["x"]]))
    c.append(single("reducemean_18_noop_no_axes",
                    "ReduceMean opset 18 noop_with_empty_axes=1, axes omitted: identity", 18,
                    "ReduceMean", {"x": [2, 3, 4]}, attrs={"noop_with_empty_axes": 1},
                    reference=lambda f: [f["x"]]))
    for kd in (1, 0):
        c.append(single(f"reducesum_13_axes_input_keepdims{kd}",
                        f"ReduceSum opset 13 axes as input [0,-1], keepdims={kd}", 13,
                        "ReduceSum", {"x": [2, 3, 4]}, attrs={"keepdims": kd},
                        extra_inputs=["axes"], initializers=const(axes=i64(0, -1)),
                        reference=lambda f, kd=kd: [f["x"].sum(axis=(0, 2), keepdims=bool(kd))]))
    c.append(single("reducesum_13_no_axes", "ReduceSum opset 13 no axes input: reduce all, keepdims=1",
                    13, "ReduceSum", {"x": [2, 3, 4]},
                    reference=lambda f: [f["x"].sum(keepdims=True)]))

    # ---- Gather ----
    c.append(single("gather_2d_indices_axis0", "Gather axis=0, data [5,4], indices [3,2] -> [3,2,4]",
                    13, "Gather", {"data": [5, 4], "indices": [3, 2]}, attrs={"axis": 0},
                    in_types={"indices": I64},
                    feeds={"indices": np.array([[0, 2], [4, 1], [3, 3]], np.int64)},
                    reference=lambda f: [np.take(f["data"], f["indices"], axis=0)]))
    c.append(single("gather_2d_indices_axis1",
                    "Gather axis=1, data [3,5,2], indices [2,2] -> [3,2,2,2]", 13, "Gather",
                    {"data": [3, 5, 2], "indices": [2, 2]}, attrs={"axis": 1},
                    in_types={"indices": I64},
                    feeds={"indices": np.array([[4, 0], [1, 1]], np.int64)},
                    reference=lambda f: [np.take(f["data"], f["indices"], axis=1)]))
    c.append(single("gather_negative_indices", "Gather axis=0 with negative indices (-1 = last)",
                    13, "Gather", {"data": [5, 4], "indices": [2, 2]}, attrs={"axis": 0},
                    in_types={"indices": I64},
                    feeds={"indices": np.array([[-1, 0], [-5, 2]], np.int64)},
                    reference=lambda f: [np.take(f["data"], f["indices"], axis=0)]))
    c.append(Case("gather_scalar_index", "Gather axis=1 with a rank-0 index drops the axis: [3,5,2]->[3,2]",
                  13, [node("Gather", ["data", "idx"], ["y"], axis=1)],
                  [("data", F, [3, 5, 2])], [("y", F, None)], const(idx=np.array(-2, np.int64)),
                  reference=lambda f: [f["data"][:, -2]]))
    c.append(Case("gather_3d_indices_embedding",
                  "Embedding-style Gather: table [2,4] axis 0, int64 indices [2,3,5] -> [2,3,5,4]",
                  13, [node("Gather", ["table", "indices"], ["y"], axis=0)],
                  [("table", F, [2, 4]), ("indices", I64, [2, 3, 5])], [("y", F, None)],
                  feeds={"indices": np.random.default_rng(7).integers(0, 2, [2, 3, 5]).astype(np.int64)},
                  reference=lambda f: [f["table"][f["indices"]]]))

    # ---- Softmax (all cases share one input) ----
    def softmax_11_ref(f):  # opset < 13: coerce to 2-D at `axis`, normalise each row
        return [softmax_np(f["x"].reshape(2, 12), 1).reshape(2, 3, 4)]

    c.append(single("softmax_11_axis1_rank3",
                    "Softmax opset 11 axis=1 on [2,3,4]: normalises over the flattened [3*4] block",
                    11, "Softmax", {"x": [2, 3, 4]}, attrs={"axis": 1},
                    seed_key="softmax", reference=softmax_11_ref))
    c.append(single("softmax_11_default_axis",
                    "Softmax opset 11 default axis=1 on rank 3 (flattening)", 11, "Softmax",
                    {"x": [2, 3, 4]}, seed_key="softmax", reference=softmax_11_ref))
    c.append(single("softmax_13_axis_neg1", "Softmax opset 13 axis=-1 on [2,3,4]", 13, "Softmax",
                    {"x": [2, 3, 4]}, attrs={"axis": -1}, seed_key="softmax",
                    reference=lambda f: [softmax_np(f["x"], -1)]))
    c.append(single("softmax_13_axis1_rank3",
                    "Softmax opset 13 axis=1 on [2,3,4]: per-axis, no flattening", 13, "Softmax",
                    {"x": [2, 3, 4]}, attrs={"axis": 1}, seed_key="softmax",
                    reference=lambda f: [softmax_np(f["x"], 1)]))
    c.append(single("logsoftmax_13_axis_neg1", "LogSoftmax opset 13 axis=-1", 13, "LogSoftmax",
                    {"x": [2, 3, 4]}, attrs={"axis": -1}, seed_key="softmax",
                    reference=lambda f: [np.log(softmax_np(f["x"], -1))]))

    # ---- Slice ----
    int64_max = np.iinfo(np.int64).max
    int64_min = np.iinfo(np.int64).min
    c.append(single("slice_negative_starts", "Slice axis 1 starts=-3 ends=INT64_MAX (last 3 columns)",
                    13, "Slice", {"x": [5, 6]}, extra_inputs=["starts", "ends", "axes"],
                    initializers=const(starts=i64(-3), ends=i64(int64_max), axes=i64(1)),
                    reference=lambda f: [f["x"][:, -3:]]))
    c.append(single("slice_reverse", "Slice axis 0 starts=-1 ends=INT64_MIN steps=-1 (reverse)",
                    13, "Slice", {"x": [5, 6]}, extra_inputs=["starts", "ends", "axes", "steps"],
                    initializers=const(starts=i64(-1), ends=i64(int64_min), axes=i64(0),
                                       steps=i64(-1)),
                    reference=lambda f: [f["x"][::-1]]))
    c.append(single("slice_negative_step2", "Slice axes [-1,0] starts [5,1] ends [0,-1] steps [-2,2]",
                    13, "Slice", {"x": [5, 6]}, extra_inputs=["starts", "ends", "axes", "steps"],
                    initializers=const(starts=i64(5, 1), ends=i64(0, -1), axes=i64(-1, 0),
                                       steps=i64(-2, 2)),
                    reference=lambda f: [f["x"][1:-1:2, 5:0:-2]]))
    c.append(single("slice_no_axes_clamp", "Slice without axes/steps, ends past the end are clamped",
                    13, "Slice", {"x": [4, 5]}, extra_inputs=["starts", "ends"],
                    initializers=const(starts=i64(1, -10), ends=i64(100, 3)),
                    reference=lambda f: [f["x"][1:, :3]]))

    # ---- Squeeze / Unsqueeze ----
    c.append(single("squeeze_11_axes_attr", "Squeeze opset 11 axes=[0,-2] attribute on [1,3,1,4]",
                    11, "Squeeze", {"x": [1, 3, 1, 4]}, attrs={"axes": [0, -2]},
                    reference=lambda f: [f["x"].reshape(3, 4)]))
    c.append(single("squeeze_13_axes_input", "Squeeze opset 13 axes as input [2] on [1,3,1,4]",
                    13, "Squeeze", {"x": [1, 3, 1, 4]}, extra_inputs=["axes"],
                    initializers=const(axes=i64(2)),
                    reference=lambda f: [f["x"].reshape(1, 3, 4)]))
    c.append(single("squeeze_13_no_axes", "Squeeze opset 13 without axes removes all size-1 dims",
                    13, "Squeeze", {"x": [1, 3, 1, 4]},
                    reference=lambda f: [f["x"].reshape(3, 4)]))
    c.append(single("unsqueeze_11_axes_attr",
                    "Unsqueeze opset 11 axes=[0,-1] attribute on [3,4] -> [1,3,4,1]", 11,
                    "Unsqueeze", {"x": [3, 4]}, attrs={"axes": [0, -1]},
                    reference=lambda f: [f["x"].reshape(1, 3, 4, 1)]))
    c.append(single("unsqueeze_13_axes_input",
                    "Unsqueeze opset 13 axes input [1,-1] on [3,4]: negative axes index the OUTPUT rank -> [3,1,4,1]",
                    13, "Unsqueeze", {"x": [3, 4]}, extra_inputs=["axes"],
                    initializers=const(axes=i64(1, -1)),
                    reference=lambda f: [f["x"].reshape(3, 1, 4, 1)]))

    # ---- Clip ----
    c.append(single("clip_11_min_max_inputs", "Clip opset 11 with min=-0.5 max=0.75 as scalar inputs",
                    11, "Clip", {"x": [3, 4]}, extra_inputs=["min", "max"],
                    initializers=const(min=np.array(-0.5, np.float32), max=np.array(0.75, np.float32)),
                    reference=lambda f: [np.clip(f["x"], -0.5, 0.75)]))
    c.append(single("clip_11_max_only", "Clip opset 11 with min omitted (empty name) and max=0.5",
                    11, "Clip", {"x": [3, 4]}, extra_inputs=["", "max"],
                    initializers=const(max=np.array(0.5, np.float32)),
                    reference=lambda f: [np.minimum(f["x"], 0.5)]))
    c.append(single("clip_10_attrs", "Clip opset 10 (Clip-6 semantics) with min/max attributes", 10, "Clip",
                    {"x": [3, 4]}, attrs={"min": -0.25, "max": 0.25},
                    reference=lambda f: [np.clip(f["x"], -0.25, 0.25)]))

    # ---- Pooling ----
    # All-negative input, so a pool that pads with 0 instead of -inf gives a wrong max.
    negative_x = -np.abs(np.random.default_rng(3).standard_normal([1, 2, 8, 8])).astype(np.float32) - 1
    for ceil in (1, 0):
        c.append(single(f"maxpool_ceil{ceil}_pads",
                        f"MaxPool k3 s2 pads=1 ceil_mode={ceil} on 8x8 (negative inputs; pad is -inf)",
                        12, "MaxPool", {"x": [1, 2, 8, 8]},
                        attrs={"kernel_shape": [3, 3], "strides": [2, 2], "pads": [1, 1, 1, 1],
                               "ceil_mode": ceil},
                        feeds={"x": negative_x},
                        reference=lambda f, ceil=ceil: [maxpool_ref(f["x"], 3, 2, (1, 1, 1, 1),
                                                                    bool(ceil))]))
    c.append(single("maxpool_ceil1_nopad", "MaxPool k3 s2 ceil_mode=1 no pads on 8x8 -> 4x4", 12,
                    "MaxPool", {"x": [1, 2, 8, 8]},
                    attrs={"kernel_shape": [3, 3], "strides": [2, 2], "ceil_mode": 1},
                    reference=lambda f: [maxpool_ref(f["x"], 3, 2, ceil_mode=True)]))
    c.append(single("maxpool_asym_pads", "MaxPool k2 s2 asymmetric pads [0,1,1,0]", 12, "MaxPool",
                    {"x": [1, 1, 5, 5]},
                    attrs={"kernel_shape": [2, 2], "strides": [2, 2], "pads": [0, 1, 1, 0]},
                    reference=lambda f: [maxpool_ref(f["x"], 2, 2, (0, 1, 1, 0))]))
    for cip in (1, 0):
        c.append(single(f"averagepool_count_include_pad{cip}",
                        f"AveragePool k3 s1 pads=1 count_include_pad={cip}", 11, "AveragePool",
                        {"x": [1, 2, 5, 5]},
                        attrs={"kernel_shape": [3, 3], "pads": [1, 1, 1, 1],
                               "count_include_pad": cip}, seed_key="averagepool_pads",
                        reference=lambda f, cip=cip: [avgpool_ref(f["x"], 3, 1, padding=1,
                                                                  count_include_pad=bool(cip))]))
    c.append(single("averagepool_ceil_mode", "AveragePool k3 s2 ceil_mode=1 on 6x6 (partial last window)",
                    11, "AveragePool", {"x": [1, 1, 6, 6]},
                    attrs={"kernel_shape": [3, 3], "strides": [2, 2], "ceil_mode": 1},
                    reference=lambda f: [avgpool_ref(f["x"], 3, 2, ceil_mode=True)]))
    c.append(single("globalaveragepool", "GlobalAveragePool on [2,3,4,5] -> [2,3,1,1]", 13,
                    "GlobalAveragePool", {"x": [2, 3, 4, 5]},
                    reference=lambda f: [f["x"].mean(axis=(2, 3), keepdims=True)]))

    # ---- Concat / Reshape / Expand / Where / Cast ----
    c.append(single("concat_negative_axis", "Concat axis=-2 of [2,3,4] and [2,5,4] -> [2,8,4]", 13,
                    "Concat", {"a": [2, 3, 4], "b": [2, 5, 4]}, attrs={"axis": -2},
                    reference=lambda f: [np.concatenate([f["a"], f["b"]], axis=-2)]))
    c.append(single("reshape_zero_neg1", "Reshape [2,3,4] with shape [0,-1] (0 copies dim) -> [2,12]",
                    14, "Reshape", {"x": [2, 3, 4]}, extra_inputs=["shape"],
                    initializers=const(shape=i64(0, -1)),
                    reference=lambda f: [f["x"].reshape(2, 12)]))
    c.append(single("reshape_neg1_zero_mid", "Reshape [2,3,4] with shape [-1,0,2] -> [4,3,2]", 14,
                    "Reshape", {"x": [2, 3, 4]}, extra_inputs=["shape"],
                    initializers=const(shape=i64(-1, 0, 2)),
                    reference=lambda f: [f["x"].reshape(4, 3, 2)]))
    c.append(Case("shape_gather_concat_reshape",
                  "Legacy x.view(x.size(0), -1) pattern: Shape->Gather(0)->Unsqueeze->Concat([-1])->Reshape",
                  13,
                  [node("Shape", ["x"], ["s"]),
                   node("Gather", ["s", "zero"], ["n"], axis=0),
                   node("Unsqueeze", ["n", "axes0"], ["n1"]),
                   node("Concat", ["n1", "minus1"], ["shape"], axis=0),
                   node("Reshape", ["x", "shape"], ["y"])],
                  [("x", F, ["batch", 3, 4, 5])], [("y", F, ["batch", 60])],
                  const(zero=np.array(0, np.int64), axes0=i64(0), minus1=i64(-1)),
                  feeds={"x": np.random.default_rng(11).standard_normal([2, 3, 4, 5]).astype(np.float32)},
                  reference=lambda f: [f["x"].reshape(2, -1)]))
    c.append(single("expand_rank_increase", "Expand [3,1] to shape [2,3,4]", 13, "Expand",
                    {"x": [3, 1]}, extra_inputs=["shape"], initializers=const(shape=i64(2, 3, 4)),
                    reference=lambda f: [np.broadcast_to(f["x"], (2, 3, 4))]))
    c.append(single("expand_bidirectional",
                    "Expand [2,1,4] with shape [3,1]: bidirectional broadcast -> [2,3,4]", 13,
                    "Expand", {"x": [2, 1, 4]}, extra_inputs=["shape"],
                    initializers=const(shape=i64(3, 1)),
                    reference=lambda f: [np.broadcast_to(f["x"], (2, 3, 4))]))
    c.append(Case("where_broadcast", "Where(Greater(a, 0), a, b) with a [2,3,4], b [4] broadcast", 16,
                  [node("Greater", ["a", "zero"], ["cond"]), node("Where", ["cond", "a", "b"], ["y"])],
                  [("a", F, [2, 3, 4]), ("b", F, [4])], [("y", F, None)],
                  const(zero=np.array(0.0, np.float32)),
                  reference=lambda f: [np.where(f["a"] > 0, f["a"], f["b"])]))
    c.append(single("cast_int64_to_float", "Cast int64 -> float32 (to=FLOAT)", 13, "Cast",
                    {"x": [2, 3]}, attrs={"to": TensorProto.FLOAT}, in_types={"x": I64},
                    feeds={"x": np.array([[-3, 0, 7], [2**40, -(2**20), 1]], np.int64)},
                    reference=lambda f: [f["x"].astype(np.float32)]))
    c.append(single("cast_float_to_int64", "Cast float32 -> int64 truncates toward zero", 13, "Cast",
                    {"x": [2, 3]}, attrs={"to": TensorProto.INT64}, out_type=I64,
                    feeds={"x": np.array([[-1.7, -0.5, 0.5], [1.5, 2.9, -3.0]], np.float32)},
                    reference=lambda f: [np.trunc(f["x"]).astype(np.int64)]))

    # ---- Activations ----
    c.append(single("leakyrelu", "LeakyRelu alpha=0.1", 13, "LeakyRelu", {"x": [3, 4]},
                    attrs={"alpha": 0.1},
                    reference=lambda f: [np.where(f["x"] >= 0, f["x"], 0.1 * f["x"])]))
    c.append(single("leakyrelu_default", "LeakyRelu default alpha=0.01", 13, "LeakyRelu",
                    {"x": [3, 4]},
                    reference=lambda f: [np.where(f["x"] >= 0, f["x"], 0.01 * f["x"])]))
    c.append(single("sigmoid", "Sigmoid", 13, "Sigmoid", {"x": [3, 4]},
                    reference=lambda f: [1 / (1 + np.exp(-f["x"]))]))
    c.append(single("tanh", "Tanh", 13, "Tanh", {"x": [3, 4]},
                    reference=lambda f: [np.tanh(f["x"])]))
    c.append(single("elu", "Elu alpha=0.5", 13, "Elu", {"x": [3, 4]}, attrs={"alpha": 0.5},
                    reference=lambda f: [np.where(f["x"] > 0, f["x"], 0.5 * (np.exp(f["x"]) - 1))]))
    c.append(single("hardsigmoid", "HardSigmoid alpha=0.3 beta=0.4", 13, "HardSigmoid",
                    {"x": [3, 4]}, attrs={"alpha": 0.3, "beta": 0.4},
                    feeds={"x": np.linspace(-4, 4, 12, dtype=np.float32).reshape(3, 4)},
                    reference=lambda f: [np.clip(0.3 * f["x"] + 0.4, 0, 1)]))
    c.append(single("hardsigmoid_default", "HardSigmoid defaults alpha=0.2 beta=0.5 (not torch's 1/6)",
                    13, "HardSigmoid", {"x": [3, 4]},
                    feeds={"x": np.linspace(-4, 4, 12, dtype=np.float32).reshape(3, 4)},
                    reference=lambda f: [np.clip(0.2 * f["x"] + 0.5, 0, 1)]))

    # ---- MatMul ----
    c.append(single("matmul_broadcast_batch", "MatMul [2,1,3,4] x [5,4,6] -> [2,5,3,6]", 13,
                    "MatMul", {"a": [2, 1, 3, 4], "b": [5, 4, 6]},
                    reference=lambda f: [np.matmul(f["a"], f["b"])]))
    c.append(single("matmul_1d_left", "MatMul [4] x [2,4,6] -> [2,6] (1-D lhs is a row vector)", 13,
                    "MatMul", {"a": [4], "b": [2, 4, 6]},
                    reference=lambda f: [np.matmul(f["a"], f["b"])]))
    c.append(single("matmul_1d_right", "MatMul [2,3,4] x [4] -> [2,3] (1-D rhs is a column vector)",
                    13, "MatMul", {"a": [2, 3, 4], "b": [4]},
                    reference=lambda f: [np.matmul(f["a"], f["b"])]))

    # ---- Split ----
    c.append(Case("split_13_split_input", "Split opset 13 axis=0 with split input [1,2,3] on [6,4]",
                  13, [node("Split", ["x", "split"], ["y0", "y1", "y2"], axis=0)],
                  [("x", F, [6, 4])], [("y0", F, None), ("y1", F, None), ("y2", F, None)],
                  const(split=i64(1, 2, 3)),
                  reference=lambda f: np.split(f["x"], [1, 3], axis=0)))
    c.append(Case("split_13_equal", "Split opset 13 axis=-1 without split input: 3 equal parts of [2,6]",
                  13, [node("Split", ["x"], ["y0", "y1", "y2"], axis=-1)],
                  [("x", F, [2, 6])], [("y0", F, None), ("y1", F, None), ("y2", F, None)],
                  reference=lambda f: np.split(f["x"], 3, axis=-1)))
    c.append(Case("split_18_num_outputs",
                  "Split opset 18 num_outputs=3 on axis 0 of [7,4]: uneven -> [3,3,1]", 18,
                  [node("Split", ["x"], ["y0", "y1", "y2"], axis=0, num_outputs=3)],
                  [("x", F, [7, 4])], [("y0", F, None), ("y1", F, None), ("y2", F, None)],
                  reference=lambda f: np.split(f["x"], [3, 6], axis=0)))

    # ---- Pad ----
    c.append(single("pad_constant_13", "Pad opset 13 constant mode value=1.5 pads [0,0,1,2,0,0,2,1]",
                    13, "Pad", {"x": [1, 2, 3, 3]}, attrs={"mode": "constant"},
                    extra_inputs=["pads", "value"],
                    initializers=const(pads=i64(0, 0, 1, 2, 0, 0, 2, 1),
                                       value=np.array(1.5, np.float32)),
                    reference=lambda f: [np.pad(f["x"], [(0, 0), (0, 0), (1, 2), (2, 1)],
                                                constant_values=1.5)]))
    c.append(single("pad_constant_13_default_value", "Pad opset 13 constant mode, no value input (zeros)",
                    13, "Pad", {"x": [2, 3]}, extra_inputs=["pads"],
                    initializers=const(pads=i64(1, 0, 0, 2)),
                    reference=lambda f: [np.pad(f["x"], [(1, 0), (0, 2)])]))
    c.append(single("pad_constant_13_negative", "Pad opset 13 with negative pads (crop) [0,-1,1,0]",
                    13, "Pad", {"x": [3, 4]}, extra_inputs=["pads"],
                    initializers=const(pads=i64(0, -1, 1, 0)),
                    reference=lambda f: [np.pad(f["x"][:, 1:], [(0, 1), (0, 0)])]))
    c.append(single("pad_reflect_13", "Pad opset 13 reflect mode", 13, "Pad", {"x": [3, 4]},
                    attrs={"mode": "reflect"}, extra_inputs=["pads"],
                    initializers=const(pads=i64(1, 2, 1, 2)),
                    reference=lambda f: [np.pad(f["x"], [(1, 1), (2, 2)], mode="reflect")]))

    # ---- Dynamo-exporter style ----
    c.append(Case("shape_start_end", "Shape opset 15 with start=1 end=-1 on [2,3,4,5] -> [3,4]", 15,
                  [node("Shape", ["x"], ["y"], start=1, end=-1)],
                  [("x", F, [2, 3, 4, 5])], [("y", I64, None)],
                  reference=lambda f: [np.array([3, 4], np.int64)]))
    c.append(single("batchnorm_inference", "BatchNormalization (inference) epsilon=1e-3", 15,
                    "BatchNormalization",
                    {"x": [2, 3, 4, 4], "scale": [3], "bias": [3], "mean": [3], "var": [3]},
                    attrs={"epsilon": 1e-3},
                    feeds={"var": np.array([0.5, 1.0, 2.0], np.float32)},
                    reference=lambda f: [
                        (f["x"] - f["mean"][:, None, None]) / np.sqrt(f["var"][:, None, None] + 1e-3)
                        * f["scale"][:, None, None] + f["bias"][:, None, None]]))
    return c


def make_op_fixtures() -> list[dict]:
    OPS_DIR.mkdir(parents=True)
    listing = []
    print("\n=== ops ===")
    for case in build_cases():
        rng = np.random.default_rng(zlib.crc32(case.seed_key.encode()))
        feeds = {}
        graph_inputs = []
        for name, elem, shape in case.inputs:
            graph_inputs.append(helper.make_tensor_value_info(name, elem, shape))
            if name in case.feeds:
                feeds[name] = case.feeds[name]
            else:
                feeds[name] = rng.standard_normal(shape).astype(NP_OF[elem])
        inits = [numpy_helper.from_array(v, name=k) for k, v in case.initializers.items()]
        out_names = [o[0] for o in case.outputs]

        def build(outputs):
            graph = helper.make_graph(case.nodes, case.name, graph_inputs, outputs, inits)
            model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", case.opset)],
                                      producer_name="legible/scripts/make_fixtures.py")
            model.ir_version = 8
            return model

        # First run with shape-less outputs, then declare the observed output shapes
        # unless the case gives them (the checker wants a shape on every graph output).
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        untyped = build([helper.make_tensor_value_info(n, e, None) for n, e, _ in case.outputs])
        sess = ort.InferenceSession(untyped.SerializeToString(), so,
                                    providers=["CPUExecutionProvider"])
        outs = sess.run(None, feeds)
        model = build([helper.make_tensor_value_info(n, e, list(o.shape) if s is None else s)
                       for (n, e, s), o in zip(case.outputs, outs)])
        onnx.checker.check_model(model, full_check=True)
        path = OPS_DIR / f"{case.name}.onnx"
        onnx.save(model, str(path))
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        again = sess.run(None, feeds)
        for n, a, b in zip(out_names, outs, again):
            if not np.array_equal(a, b):
                raise RuntimeError(f"op case {case.name}: output {n} changed after typing outputs")

        ref_note = ""
        if case.reference is not None:
            refs = case.reference(feeds)
            for n, got, ref in zip(out_names, outs, refs):
                ref = np.asarray(ref)
                if got.shape != ref.shape or not np.allclose(got, ref, atol=1e-5, rtol=1e-5):
                    raise RuntimeError(f"op case {case.name}: onnxruntime disagrees with the "
                                       f"numpy reference for {n}: {got.shape} vs {ref.shape}")
            ref_note = " (numpy reference agrees)"

        arrays = dict(feeds)
        arrays.update({f"expected_{n}": o for n, o in zip(out_names, outs)})
        np.savez(OPS_DIR / f"{case.name}.npz", **arrays)
        shapes = {n: list(o.shape) for n, o in zip(out_names, outs)}
        print(f"{case.name:40s} opset {case.opset:2d} -> {shapes}{ref_note}")
        listing.append({
            "name": case.name,
            "description": case.description,
            "opset": case.opset,
            "inputs": [n for n, _, _ in case.inputs],
            "outputs": out_names,
        })
    with open(OPS_DIR / "cases.json", "w") as fh:
        json.dump(listing, fh, indent=2)
        fh.write("\n")
    return listing


# --------------------------------------------------------------------------


def main() -> None:
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, onnx {onnx.__version__}, onnxruntime {ort.__version__}")
    if OUT_DIR.exists():
        shutil.rmtree(OUT_DIR)
    OUT_DIR.mkdir(parents=True)

    manifest = [make_network_fixture(i, name) for i, name in enumerate(NETWORKS)]
    with open(OUT_DIR / "manifest.json", "w") as fh:
        json.dump(manifest, fh, indent=2)
        fh.write("\n")

    cases = make_op_fixtures()
    dynamo_opsets = sorted({m["dynamo_opset"] for m in manifest})
    print(f"\nwrote {len(manifest)} networks (dynamo opset {dynamo_opsets}, legacy opset "
          f"{LEGACY_OPSET}) and {len(cases)} op cases to {OUT_DIR.relative_to(REPO_ROOT)}")


if __name__ == "__main__":
    main()
