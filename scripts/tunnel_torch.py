#!/usr/bin/env python3
"""PyTorch twin of the paper's tunnel Q-network (src/models/paper_tunnel.rs).

Loads models/tunnel/tunnel.safetensors with the architecture spec from
models/tunnel/set.toml, exports models/tunnel/tunnel.onnx (dynamic batch
axis, opset 17), checks it against onnxruntime on models/tunnel/states.npy,
and writes models/tunnel/qvalues.npy (the Q-values PyTorch gives for those
states, policy 0's view) for the tests.

    /work/venv/bin/python scripts/tunnel_torch.py [--dir models/tunnel]

Same maths as the candle module: every cell of the three W x S matrices is
embedded as w_i + s_j + t_ij with t_ij = t_0 + x_ij (t_1 - t_0) (exactly the
lookup for 0/1 cells), phi (Conv2d, ReLU)* shared by the matrices, flatten
channel-major, concat <phi(M0), phi(M1), phi(M2)>, psi (Linear, ReLU)* ->
Linear -> 3 Q-values.
"""
import argparse
import pathlib
import tomllib

import numpy as np
import torch
from safetensors.torch import load_file
from torch import nn


class Embedding(nn.Module):
    def __init__(self, width, sight, e):
        super().__init__()
        self.w = nn.Parameter(torch.zeros(width, e))
        self.s = nn.Parameter(torch.zeros(sight, e))
        self.t = nn.Parameter(torch.zeros(2, e))

    def forward(self, x):  # x: [N*M, 1, W, S] float 0/1
        e = self.t.shape[1]
        base = self.w.t().reshape(e, -1, 1) + self.s.t().reshape(e, 1, -1) + self.t[0].reshape(e, 1, 1)
        dt = (self.t[1] - self.t[0]).reshape(1, e, 1, 1)
        return x * dt + base.unsqueeze(0)


class PaperTunnel(nn.Module):
    def __init__(self, spec):
        super().__init__()
        self.m = spec.get("matrices", 3)
        self.width, self.sight = spec.get("width", 12), spec.get("sight", 20)
        e = spec.get("embedding", 100)
        phi = spec.get("phi", [100, 100, 100, 100])
        stride = spec.get("stride", [1, 1, 2, 2])
        k, pad = spec.get("kernel", 3), spec.get("padding", 1)
        self.emb = Embedding(self.width, self.sight, e)
        chans = [e] + phi
        self.phi = nn.ModuleList(
            nn.Conv2d(chans[i], chans[i + 1], k, stride=stride[i], padding=pad) for i in range(len(phi))
        )
        h, w = self.width, self.sight
        for s in stride:
            h, w = (h + 2 * pad - k) // s + 1, (w + 2 * pad - k) // s + 1
        sizes = [self.m * chans[-1] * h * w] + spec.get("psi", [200, 200, 50]) + [spec.get("actions", 3)]
        self.psi = nn.ModuleList(nn.Linear(sizes[i], sizes[i + 1]) for i in range(len(sizes) - 1))

    def forward(self, states):  # [N, M, W, S] int64
        n = states.shape[0]
        x = states.to(torch.float32).reshape(-1, 1, self.width, self.sight)
        x = self.emb(x)
        for conv in self.phi:
            x = torch.relu(conv(x))
        x = x.reshape(n, -1)
        for i, layer in enumerate(self.psi):
            x = layer(x)
            if i + 1 < len(self.psi):
                x = torch.relu(x)
        return x


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", default="models/tunnel")
    args = ap.parse_args()
    d = pathlib.Path(args.dir)
    spec = dict(tomllib.loads((d / "set.toml").read_text())["network"]["arch"])
    assert spec.pop("kind") == "paper_tunnel"
    net = PaperTunnel(spec)
    net.load_state_dict(load_file(str(d / "tunnel.safetensors")))
    net.eval()

    states = np.load(d / "states.npy")  # [N, 2 + C, W, S] int64
    view0 = torch.from_numpy(states[:, [2, 0, 1]].astype(np.int64))
    with torch.no_grad():
        q = net(view0).numpy()
    np.save(d / "qvalues.npy", q.astype(np.float32))

    onnx_path = d / "tunnel.onnx"
    torch.onnx.export(
        net,
        (view0[:2],),
        str(onnx_path),
        input_names=["states"],
        output_names=["q"],
        dynamic_axes={"states": {0: "N"}, "q": {0: "N"}},
        opset_version=17,
        dynamo=False,
    )
    import onnxruntime as ort

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    q_ort = sess.run(None, {"states": view0.numpy()})[0]
    err = float(np.abs(q_ort - q).max())
    print(f"{onnx_path}: {len(states)} states, max |onnxruntime - torch| = {err:.2e}")
    assert err < 1e-4, err


if __name__ == "__main__":
    main()
