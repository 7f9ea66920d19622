#!/usr/bin/env python3
"""Build the small ONNX policy fixtures of the test suite and their reference outputs.

    python3 tools/make_onnx_fixtures.py [OUT_DIR]      # default ope/tests/fixtures/onnx

Needs the ``onnx`` and ``numpy`` packages only (no PyTorch): every graph is written with
``onnx.helper`` from fixed seeded weights, and its outputs on fixed inputs are computed with
numpy in float32 and written to ``reference.json`` beside the models. The Rust evaluator
(``ope::onnx``) is tested against those outputs. Running the script again writes the same
bytes. The models map the sepsis simulator's 21 features to its 8 actions:

- ``q.onnx``: a Q network ``x -> Relu(x W1 + b1) W2 + b2`` (MatMul/Add/Relu), input ``x`` of
  shape (N, 21) with a dynamic batch ``N``, output ``q`` (N, 8); ``q.opesel`` is the same
  network in opesel's own format (what ``tools/torch_to_opesel.py --from-json`` writes), so the
  two forms of one policy can be scored side by side;
- ``logits.onnx``: the same structure with other weights, read as softmax logits;
- ``probs.onnx``: that logits network followed by ``Softmax(axis=1)``: probabilities;
- ``action.onnx``: the graph d3rlpy's ``save_policy("policy.onnx")`` exports for a discrete
  Q-learning algorithm: input ``input_0`` (batch_size, 21) float32, a standard observation
  scaler (Sub, Div), Gemm layers with ``transB=1`` (PyTorch's Linear), ``ArgMax(axis=1,
  keepdims=0)`` to the greedy action ``output_0`` (batch_size,) int64;
- ``nonfinite.onnx``: a Q network whose outputs are divided by zero (refused: not finite).
"""

import json
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

FEATURES = 21
ACTIONS = 8
HIDDEN = 16
OPSET = 13
ROWS = 32

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from torch_to_opesel import encode  # noqa: E402  (opesel's network bytes, no PyTorch needed)


def model(nodes, inputs, outputs, initializers, name):
    graph = helper.make_graph(nodes, name, inputs, outputs, initializer=initializers)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="opesel-fixtures")
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m


def dense(rng, n_in, n_out):
    w = rng.normal(0.0, 1.0 / np.sqrt(n_in), size=(n_in, n_out)).astype(np.float32)
    b = rng.normal(0.0, 0.1, size=(n_out,)).astype(np.float32)
    return w, b


def mlp_graph(name, w1, b1, w2, b2, out_name, softmax=False, divide_by_zero=False):
    """``x -> Relu(x W1 + b1) W2 + b2`` with MatMul/Add (W as in x out)."""
    init = [numpy_helper.from_array(a, n) for a, n in [(w1, "w1"), (b1, "b1"), (w2, "w2"), (b2, "b2")]]
    last = "z" if (softmax or divide_by_zero) else out_name
    nodes = [
        helper.make_node("MatMul", ["x", "w1"], ["h0"]),
        helper.make_node("Add", ["h0", "b1"], ["h1"]),
        helper.make_node("Relu", ["h1"], ["h"]),
        helper.make_node("MatMul", ["h", "w2"], ["o0"]),
        helper.make_node("Add", ["o0", "b2"], [last]),
    ]
    if softmax:
        nodes.append(helper.make_node("Softmax", ["z"], [out_name], axis=1))
    if divide_by_zero:
        init.append(numpy_helper.from_array(np.zeros((ACTIONS,), np.float32), "zero"))
        nodes.append(helper.make_node("Div", ["z", "zero"], [out_name]))
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", FEATURES])
    y = helper.make_tensor_value_info(out_name, TensorProto.FLOAT, ["N", ACTIONS])
    return model(nodes, [x], [y], init, name)


def mlp(x, w1, b1, w2, b2):
    return np.maximum(x @ w1 + b1, np.float32(0)) @ w2 + b2


def softmax(z):
    e = np.exp(z - z.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "ope", "tests", "fixtures", "onnx")
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(20240514)
    x = rng.uniform(0.0, 1.0, size=(ROWS, FEATURES)).astype(np.float32)
    ref = {"features": FEATURES, "actions": ACTIONS, "inputs": x.tolist(), "outputs": {}}

    # The Q network, and the same weights in opesel's format (PyTorch's (out, in) layout in).
    qw = dense(rng, FEATURES, HIDDEN) + dense(rng, HIDDEN, ACTIONS)
    write(out, "q.onnx", mlp_graph("q", *qw, "q"))
    layers = [(qw[0].T.astype(np.float64).tolist(), qw[1].tolist()), (qw[2].T.astype(np.float64).tolist(), qw[3].tolist())]
    with open(os.path.join(out, "q.opesel"), "wb") as f:
        f.write(encode(layers))
    ref["outputs"]["q"] = mlp(x, *qw).tolist()

    lw = dense(rng, FEATURES, HIDDEN) + dense(rng, HIDDEN, ACTIONS)
    # Wider logits, so the softmax is far from uniform.
    lw = (lw[0], lw[1], lw[2] * np.float32(3), lw[3])
    write(out, "logits.onnx", mlp_graph("logits", *lw, "logits"))
    ref["outputs"]["logits"] = mlp(x, *lw).tolist()
    write(out, "probs.onnx", mlp_graph("probs", *lw, "probs", softmax=True))
    ref["outputs"]["probs"] = softmax(mlp(x, *lw)).tolist()

    write(out, "nonfinite.onnx", mlp_graph("nonfinite", *qw, "q", divide_by_zero=True))

    # d3rlpy's export of a discrete Q-learning policy: scaler, Gemm(transB=1) layers, ArgMax.
    aw = dense(rng, FEATURES, HIDDEN) + dense(rng, HIDDEN, ACTIONS)
    mean = rng.uniform(0.3, 0.7, size=(FEATURES,)).astype(np.float32)
    std = rng.uniform(0.2, 0.4, size=(FEATURES,)).astype(np.float32)
    init = [
        numpy_helper.from_array(mean, "scaler.mean"),
        numpy_helper.from_array(std, "scaler.std"),
        numpy_helper.from_array(np.ascontiguousarray(aw[0].T), "fc1.weight"),
        numpy_helper.from_array(aw[1], "fc1.bias"),
        numpy_helper.from_array(np.ascontiguousarray(aw[2].T), "fc2.weight"),
        numpy_helper.from_array(aw[3], "fc2.bias"),
    ]
    nodes = [
        helper.make_node("Sub", ["input_0", "scaler.mean"], ["centred"]),
        helper.make_node("Div", ["centred", "scaler.std"], ["scaled"]),
        helper.make_node("Gemm", ["scaled", "fc1.weight", "fc1.bias"], ["h0"], transB=1),
        helper.make_node("Relu", ["h0"], ["h"]),
        helper.make_node("Gemm", ["h", "fc2.weight", "fc2.bias"], ["q"], transB=1),
        helper.make_node("ArgMax", ["q"], ["output_0"], axis=1, keepdims=0),
    ]
    inp = helper.make_tensor_value_info("input_0", TensorProto.FLOAT, ["batch_size", FEATURES])
    outp = helper.make_tensor_value_info("output_0", TensorProto.INT64, ["batch_size"])
    write(out, "action.onnx", model(nodes, [inp], [outp], init, "torch_jit"))
    q = mlp((x - mean) / std, *aw)
    ref["outputs"]["action"] = q.argmax(axis=1).tolist()
    gaps = np.sort(q, axis=1)
    ref["min_top2_gap"] = float(np.min(gaps[:, -1] - gaps[:, -2]))

    with open(os.path.join(out, "reference.json"), "w") as f:
        json.dump(ref, f, indent=None, separators=(",", ":"))
        f.write("\n")


def write(out, name, m):
    with open(os.path.join(out, name), "wb") as f:
        f.write(m.SerializeToString())


if __name__ == "__main__":
    main()
