"""Fixtures for the GRU and LSTM ops (run by hand, not in CI):
``tests/fixtures/onnx/recurrent/``.

* PyTorch exports of recurrent Q-networks (a window of observations in,
  Q-values out): ``nn.GRU`` (DRQN-style, batch_first), a 2-layer
  ``nn.LSTM``, a bidirectional ``nn.LSTM``; legacy exporter, opset 17,
  dynamic batch. The expected outputs are PyTorch's (onnxruntime checked to
  agree).
* Hand-built single-node graphs for what PyTorch never writes: GRU with
  ``linear_before_reset = 0``, reverse direction and ``clip``; LSTM with
  peepholes, ``input_forget``, other activations, and initial states as
  inputs. The expected outputs are onnxruntime's.

Each case is ``NAME.onnx`` + ``NAME.npz`` (the inputs by name and
``expected_<output>``); ``cases.json`` lists them.

    python scripts/make_recurrent_fixtures.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
import torch.nn as nn
from onnx import TensorProto, helper, numpy_helper

OUT = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "onnx" / "recurrent"


class DrqnGru(nn.Module):
    def __init__(self, obs=4, hidden=16, actions=3):
        super().__init__()
        self.gru = nn.GRU(obs, hidden, batch_first=True)
        self.q = nn.Linear(hidden, actions)

    def forward(self, x):
        y, _ = self.gru(x)
        return self.q(y[:, -1])


class DeepLstm(nn.Module):
    def __init__(self, obs=5, hidden=12, actions=4, bidirectional=False, layers=2):
        super().__init__()
        self.lstm = nn.LSTM(obs, hidden, num_layers=layers, batch_first=True,
                            bidirectional=bidirectional)
        self.q = nn.Linear(hidden * (2 if bidirectional else 1), actions)

    def forward(self, x):
        y, _ = self.lstm(x)
        return self.q(y[:, -1])


def ort_run(model_bytes, feeds):
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sess = ort.InferenceSession(model_bytes, so, providers=["CPUExecutionProvider"])
    return sess.run(None, feeds), [o.name for o in sess.get_outputs()]


def torch_case(name, model, obs, seq=6, batch=3):
    torch.manual_seed(0)
    model.eval()
    x = torch.rand(batch, seq, obs)
    with torch.no_grad():
        want = model(x).numpy()
    path = OUT / f"{name}.onnx"
    torch.onnx.export(model, (x,), str(path), dynamo=False, opset_version=17,
                      input_names=["obs"], output_names=["q"],
                      dynamic_axes={"obs": {0: "batch"}, "q": {0: "batch"}})
    feeds = {"obs": x.numpy()}
    got, _ = ort_run(path.read_bytes(), feeds)
    assert np.allclose(got[0], want, atol=1e-5), f"{name}: onnxruntime vs torch"
    np.savez(OUT / f"{name}.npz", obs=feeds["obs"], expected_q=want)
    return {"name": name, "source": "torch"}


def node_case(name, op, inputs, attrs, outputs, inits, feeds):
    """inputs: [(name, shape)] run-time f32 inputs; inits: {name: array}."""
    node = helper.make_node(op, [n for n in inputs_order(op, inputs, inits)], outputs, **attrs)
    graph_inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in inputs]
    untyped = [helper.make_tensor_value_info(o, TensorProto.FLOAT, None) for o in outputs if o]
    graph = helper.make_graph([node], name, graph_inputs, untyped,
                              [numpy_helper.from_array(v, name=k) for k, v in inits.items()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 14)],
                              producer_name="legible/scripts/make_recurrent_fixtures.py")
    model.ir_version = 8
    got, names = ort_run(model.SerializeToString(), feeds)
    model.graph.ClearField("output")
    model.graph.output.extend([helper.make_tensor_value_info(n, TensorProto.FLOAT, list(g.shape))
                         for n, g in zip(names, got)])
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(OUT / f"{name}.onnx"))
    np.savez(OUT / f"{name}.npz", **feeds, **{f"expected_{n}": g for n, g in zip(names, got)})
    return {"name": name, "source": "onnxruntime"}


SLOTS = {"GRU": ["X", "W", "R", "B", "sequence_lens", "initial_h"],
         "LSTM": ["X", "W", "R", "B", "sequence_lens", "initial_h", "initial_c", "P"]}


def inputs_order(op, inputs, inits):
    present = {n for n, _ in inputs} | set(inits)
    names = [s if s in present else "" for s in SLOTS[op]]
    while names and names[-1] == "":
        names.pop()
    return names


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(7)
    r = lambda *s: (rng.standard_normal(s) * 0.5).astype(np.float32)
    cases = [
        torch_case("drqn_gru", DrqnGru(), obs=4),
        torch_case("lstm_2_layers", DeepLstm(), obs=5),
        torch_case("lstm_bidirectional", DeepLstm(bidirectional=True, layers=1), obs=5),
    ]
    T, B, I, H = 5, 2, 3, 4
    cases.append(node_case(
        "gru_reverse_clip_reset_after", "GRU", [("X", [T, B, I]), ("initial_h", [1, B, H])],
        {"hidden_size": H, "direction": "reverse", "clip": 1.5, "linear_before_reset": 0},
        ["Y", "Y_h"], {"W": r(1, 3 * H, I), "R": r(1, 3 * H, H), "B": r(1, 6 * H)},
        {"X": r(T, B, I) * 3, "initial_h": r(1, B, H)}))
    cases.append(node_case(
        "gru_bidirectional_no_bias", "GRU", [("X", [T, B, I])],
        {"hidden_size": H, "direction": "bidirectional",
         "activations": ["HardSigmoid", "Tanh", "Sigmoid", "LeakyRelu"],
         "activation_alpha": [0.3, 0.1], "activation_beta": [0.4]},
        ["Y", "Y_h"], {"W": r(2, 3 * H, I), "R": r(2, 3 * H, H)}, {"X": r(T, B, I)}))
    # (onnxruntime has no layout = 1 LSTM; the Rust tests compare layout 1
    # against this case transposed.)
    cases.append(node_case(
        "lstm_peepholes_initial_states", "LSTM",
        [("X", [T, B, I]), ("initial_h", [1, B, H]), ("initial_c", [1, B, H])],
        {"hidden_size": H},
        ["Y", "Y_h", "Y_c"],
        {"W": r(1, 4 * H, I), "R": r(1, 4 * H, H), "B": r(1, 8 * H), "P": r(1, 3 * H)},
        {"X": r(T, B, I), "initial_h": r(1, B, H), "initial_c": r(1, B, H)}))
    cases.append(node_case(
        "lstm_input_forget_reverse", "LSTM", [("X", [T, B, I])],
        {"hidden_size": H, "direction": "reverse", "input_forget": 1, "clip": 2.0,
         "activations": ["Sigmoid", "Softsign", "Relu"]},
        ["Y", "Y_h", "Y_c"], {"W": r(1, 4 * H, I), "R": r(1, 4 * H, H), "B": r(1, 8 * H)},
        {"X": r(T, B, I) * 2}))
    with open(OUT / "cases.json", "w") as fh:
        json.dump(cases, fh, indent=2)
        fh.write("\n")
    print(f"wrote {len(cases)} cases to {OUT}")


if __name__ == "__main__":
    main()
