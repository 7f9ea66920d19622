"""Candidate policies as the artifact bytes the coordinator's workers read.

Policies are uploaded as content-addressed artifacts (``PUT /v1/artifacts/{sha256}``) and
named in a study spec by that hash. The format must match the study's ``approximator``:

- **tabular**: ``opesel.tabular_greedy_policy.v1`` JSON, the greedy action of every discrete
  state (:meth:`Policy.from_actions`, or :meth:`Policy.from_probabilities` for a table whose
  rows are one-hot);
- **any study**: an action table (``opesel.action_table.v1`` JSON), the candidate's action
  probabilities on every step of the study's validation dataset, one row per step in dataset
  order (the SCOPE-RL/OBP convention; :meth:`Policy.from_action_table`); stochastic rows are
  evaluated as stochastic (not by AM, whose rollouts leave the dataset's states);
- **neural**: opesel's own network bytes (``ope::nn``: magic ``OPNN``, version 1, the layer
  widths, float32 parameters, an FNV-1a 64 checksum), a ReLU MLP from features to one Q-value
  (or logit) per action whose greedy action is the policy (:meth:`Policy.from_layers`, or
  :meth:`Policy.from_torch` for a PyTorch ``nn.Sequential`` of ``Linear`` and ``ReLU``);
- **neural**: an ONNX model (``opesel.onnx_policy.v1``: one JSON header line naming what its
  output is, then the ``.onnx`` bytes unchanged, as ``opesel policy upload --format onnx``
  stores it): float32 features ``(batch, d)`` to Q-values, logits, probabilities or the action
  (:meth:`Policy.from_onnx`; :meth:`Policy.from_torch` exports any module to ONNX,
  :meth:`Policy.from_d3rlpy` uses d3rlpy's own ``save_policy`` export). ``logits`` and
  ``probs`` models are scored as stochastic policies; the worker runs the model on every state
  an estimator needs, so WIS, FQE, WDR and AM all take it.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import inspect
import json
import struct
from dataclasses import dataclass
import os
import tempfile
from typing import Literal, Optional, Sequence, Tuple, Union

import numpy as np

from .errors import DataError

TABULAR_GREEDY_POLICY_FORMAT = "opesel.tabular_greedy_policy.v1"
ONNX_POLICY_FORMAT = "opesel.onnx_policy.v1"
ONNX_OUTPUTS = ("q", "logits", "probs", "action")
ACTION_TABLE_FORMAT = "opesel.action_table.v1"
MODEL_MAGIC = b"OPNN"
MODEL_FORMAT_VERSION = 1


def _fnv1a64(data: bytes) -> int:
    h = 0xCBF29CE484222325
    for b in data:
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


@contextlib.contextmanager
def _legacy_onnx_export():
    """While open, ``torch.onnx.export`` uses the TorchScript exporter (``dynamo=False``).

    d3rlpy (2.8) passes ``save_policy``'s traced TorchScript function to
    ``torch.onnx.export``, whose default from torch 2.9 on is the ``torch.export`` exporter,
    which refuses it (and needs ``onnxscript``); the TorchScript exporter writes the same
    model as older torch did. Older torch, without the ``dynamo`` argument, is left as it is."""
    try:
        import torch.onnx
    except ImportError:  # pragma: no cover - d3rlpy needs torch
        yield
        return
    export = torch.onnx.export
    if "dynamo" not in inspect.signature(export).parameters:
        yield
        return
    torch.onnx.export = functools.partial(export, dynamo=False)
    try:
        yield
    finally:
        torch.onnx.export = export


@dataclass(frozen=True)
class Policy:
    """A policy artifact: its bytes and the approximator whose studies can use it."""

    data: bytes
    #: The studies that can use it (an action table fits any study on its dataset).
    approximator: Literal["tabular", "neural", "any"]

    @property
    def sha256(self) -> str:
        """The artifact's hash, under which it is uploaded and named in a study spec."""
        return hashlib.sha256(self.data).hexdigest()

    @classmethod
    def from_actions(cls, actions, n_actions: int) -> "Policy":
        """The deterministic tabular policy taking ``actions[s]`` in discrete state ``s``."""
        a = np.asarray(actions)
        if a.ndim != 1 or a.size == 0:
            raise DataError(f"actions must be a non-empty 1-d array, got shape {a.shape}", "actions")
        if a.dtype.kind == "f" and np.all(np.isfinite(a)) and np.all(a == np.round(a)):
            a = a.astype(np.int64)
        if a.dtype.kind not in "iu":
            raise DataError(f"actions must be integers, got dtype {a.dtype}", "actions")
        if not isinstance(n_actions, (int, np.integer)) or n_actions < 1:
            raise DataError(f"n_actions must be a positive integer, got {n_actions!r}", "n_actions")
        bad = (a < 0) | (a >= n_actions)
        if bad.any():
            s = int(np.argmax(bad))
            raise DataError(f"action {a[s]} of state {s} is not in 0..{n_actions}", f"actions[{s}]")
        body = {
            "format": TABULAR_GREEDY_POLICY_FORMAT,
            "n_states": int(a.size),
            "n_actions": int(n_actions),
            "actions": [int(x) for x in a.tolist()],
        }
        return cls(json.dumps(body, separators=(",", ":")).encode(), "tabular")

    @classmethod
    def from_action_table(cls, probs, dataset=None) -> "Policy":
        """A candidate given by its action probabilities ``probs`` of shape (n_rows,
        n_actions): row ``i`` is the policy at step ``i`` of the validation dataset (dataset
        order, the action-less final steps included: ``Dataset.features[i]`` is that step's
        state). Rows must be non-negative and sum to 1 within 1e-6; a one-hot row is a
        deterministic step. With ``dataset`` (a :class:`~opesel.Dataset`) the shape is
        checked against it here; the coordinator checks it at study creation in any case."""
        p = np.asarray(probs, dtype=np.float64)
        if p.ndim != 2 or p.shape[0] == 0 or p.shape[1] == 0:
            raise DataError(f"an action table has shape (n_rows, n_actions), got {p.shape}", "probs")
        bad = ~np.isfinite(p) | (p < 0)
        if bad.any():
            r, a = np.argwhere(bad)[0]
            raise DataError(f"p{a} = {p[r, a]} is not a probability", f"probs[{r}]")
        sums = p.sum(axis=1)
        off = np.abs(sums - 1.0) > 1e-6
        if off.any():
            r = int(np.argmax(off))
            raise DataError(f"row {r} sums to {sums[r]}, not 1 (within 1e-6)", f"probs[{r}]")
        if dataset is not None:
            if p.shape != (dataset.n_steps, dataset.n_actions):
                raise DataError(
                    f"the table is {p.shape[0]} × {p.shape[1]}, the dataset has {dataset.n_steps} steps and "
                    f"{dataset.n_actions} actions (one row per step, in dataset order)",
                    "probs",
                )
        body = {"format": ACTION_TABLE_FORMAT, "n_rows": int(p.shape[0]), "n_actions": int(p.shape[1]),
                "probs": p.reshape(-1).tolist()}
        return cls(json.dumps(body, separators=(",", ":"), allow_nan=False).encode(), "any")

    @classmethod
    def from_probabilities(cls, probs) -> "Policy":
        """A tabular policy from an action-probability table of shape (n_states, n_actions).

        A greedy table over discrete states is deterministic, so every row must be one-hot
        (a stochastic row is refused rather than silently made greedy); a stochastic policy
        is an action table over the dataset's steps (:meth:`from_action_table`).
        """
        p = np.asarray(probs, dtype=np.float64)
        if p.ndim != 2 or p.shape[0] == 0 or p.shape[1] == 0:
            raise DataError(f"probabilities must have shape (n_states, n_actions), got {p.shape}", "probs")
        if not np.all(np.isfinite(p)) or np.any(p < 0):
            s = int(np.argmax((~np.isfinite(p) | (p < 0)).any(axis=1)))
            raise DataError("probabilities must be finite and non-negative", f"probs[{s}]")
        sums = p.sum(axis=1)
        off = np.abs(sums - 1.0) > 1e-6
        if off.any():
            s = int(np.argmax(off))
            raise DataError(f"row {s} sums to {sums[s]}, not 1", f"probs[{s}]")
        greedy = p.argmax(axis=1)
        stochastic = p.max(axis=1) < 1.0 - 1e-6
        if stochastic.any():
            s = int(np.argmax(stochastic))
            raise DataError(
                f"row {s} is stochastic; a state table must be one-hot (use Policy.from_action_table "
                "for a stochastic policy on the dataset's steps)",
                f"probs[{s}]",
            )
        return cls.from_actions(greedy, p.shape[1])

    @classmethod
    def from_layers(cls, layers: Sequence[Tuple[np.ndarray, np.ndarray]]) -> "Policy":
        """A neural policy from its dense layers ``[(W, b), …]``, input first; ReLU between
        layers, linear output, one output per action (the greedy action is the policy).
        ``W`` has PyTorch's ``nn.Linear`` shape (out, in)."""
        if not layers:
            raise DataError("a network needs at least one layer", "layers")
        widths = []
        params = []
        for i, (w, b) in enumerate(layers):
            w = np.asarray(w, dtype=np.float32)
            b = np.asarray(b, dtype=np.float32)
            if w.ndim != 2 or b.shape != (w.shape[0],):
                raise DataError(f"layer {i}: weight (out, in) and bias (out,) expected, got {w.shape} and {b.shape}", f"layers[{i}]")
            if widths and widths[-1] != w.shape[1]:
                raise DataError(f"layer {i} takes {w.shape[1]} inputs, the previous layer gives {widths[-1]}", f"layers[{i}]")
            if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
                raise DataError(f"layer {i} has a non-finite parameter", f"layers[{i}]")
            if not widths:
                widths.append(w.shape[1])
            widths.append(w.shape[0])
            # ope::nn stores each layer's weights as an (in × out) row-major block, then biases.
            params.append(np.ascontiguousarray(w.T).reshape(-1))
            params.append(b)
        out = bytearray(MODEL_MAGIC)
        out += struct.pack("<II", MODEL_FORMAT_VERSION, len(widths))
        out += struct.pack(f"<{len(widths)}I", *widths)
        out += np.concatenate(params).astype("<f4").tobytes()
        out += struct.pack("<Q", _fnv1a64(bytes(out)))
        return cls(bytes(out), "neural")

    @classmethod
    def from_onnx(cls, model: Union[str, os.PathLike, bytes], output: str) -> "Policy":
        """An ONNX model (a path or the file's bytes) from float32 features ``(batch, d)`` to
        ``output``: ``"q"`` (Q-values, the greedy action is the policy), ``"logits"`` (the
        softmax is the policy), ``"probs"`` (probabilities, used as given) or ``"action"``
        (the action taken: a d3rlpy ``save_policy("policy.onnx")`` export). The same bytes as
        ``opesel policy upload FILE --format onnx --output OUTPUT``; the coordinator loads
        the model and runs it on every state of the validation dataset when the study is
        created (a 422 names the candidate and the problem)."""
        if output not in ONNX_OUTPUTS:
            raise DataError(f"output must be one of {', '.join(ONNX_OUTPUTS)}, got {output!r}", "output")
        if isinstance(model, (bytes, bytearray, memoryview)):
            data = bytes(model)
            where = "model"
        else:
            where = os.fspath(model)
            with open(where, "rb") as f:
                data = f.read()
        # A ModelProto's first field is the varint ir_version (tag 0x08); anything else is
        # not an ONNX file (the coordinator would refuse it too).
        if not data or data[0] != 0x08:
            raise DataError(f"{where} is not an ONNX model (it does not start with a ModelProto)", "model")
        header = json.dumps({"format": ONNX_POLICY_FORMAT, "output": output}, separators=(",", ":")).encode()
        return cls(header + b"\n" + data, "neural")

    @classmethod
    def from_d3rlpy(cls, algo, output: str = "action") -> "Policy":
        """A d3rlpy algorithm's greedy policy, through d3rlpy's own ONNX export
        (``algo.save_policy("policy.onnx")``: float32 observations in, the greedy action out,
        the observation scaler included). Discrete-action algorithms (DQN, DoubleDQN,
        DiscreteCQL, DiscreteBCQ, …) only: opesel's actions are discrete."""
        if not hasattr(algo, "save_policy"):
            raise DataError(f"{type(algo).__name__} has no save_policy: not a d3rlpy algorithm", "algo")
        with tempfile.TemporaryDirectory(prefix="opesel-d3rlpy-") as d:
            path = os.path.join(d, "policy.onnx")
            with _legacy_onnx_export():
                algo.save_policy(path)
            return cls.from_onnx(path, output=output)

    @classmethod
    def from_torch(
        cls,
        module,
        *,
        output: str = "q",
        n_features: Optional[int] = None,
        format: Literal["auto", "opesel", "onnx"] = "auto",
    ) -> "Policy":
        """A PyTorch module from features to ``output`` (see :meth:`from_onnx`; the torch
        extra). ``format="opesel"`` converts an ``nn.Sequential`` of ``nn.Linear`` layers with
        ``nn.ReLU`` between them to opesel's own network bytes (Q-values, greedy; exactly what
        ``tools/torch_to_opesel.py`` writes); ``format="onnx"`` exports any module with
        ``torch.onnx.export`` (a dynamic batch; ``n_features`` is the input width, read from
        the first ``nn.Linear`` when not given). ``"auto"`` (the default) takes opesel's format
        for a Q network of Linear/ReLU layers and ONNX for anything else."""
        try:
            import torch
            import torch.nn as nn
        except ImportError:  # pragma: no cover - depends on the environment
            raise ImportError("Policy.from_torch needs PyTorch: pip install 'opesel[torch]'") from None
        if format not in ("auto", "opesel", "onnx"):
            raise DataError(f"format must be auto, opesel or onnx, got {format!r}", "format")
        if output not in ONNX_OUTPUTS:
            raise DataError(f"output must be one of {', '.join(ONNX_OUTPUTS)}, got {output!r}", "output")
        if format == "opesel" or format == "auto":
            try:
                if output != "q":
                    raise DataError("opesel's network format holds Q networks (output='q')", "output")
                return cls._from_torch_sequential(module)
            except DataError:
                if format == "opesel":
                    raise
        if n_features is None:
            first = next((m for m in module.modules() if isinstance(m, nn.Linear)), None)
            if first is None:
                raise DataError("give n_features: the module has no nn.Linear to read the input width from",
                                "n_features")
            n_features = first.in_features
        was_training = module.training
        module.eval()
        try:
            with tempfile.TemporaryDirectory(prefix="opesel-torch-") as d:
                path = os.path.join(d, "policy.onnx")
                example = torch.zeros((2, int(n_features)), dtype=torch.float32)
                kwargs = dict(input_names=["x"], output_names=[output],
                              dynamic_axes={"x": {0: "batch"}, output: {0: "batch"}})
                try:
                    torch.onnx.export(module, (example,), path, dynamo=False, **kwargs)
                except TypeError:  # torch before 2.5 has no `dynamo` argument
                    torch.onnx.export(module, (example,), path, **kwargs)
                return cls.from_onnx(path, output=output)
        finally:
            module.train(was_training)

    @classmethod
    def _from_torch_sequential(cls, module) -> "Policy":
        """opesel's network bytes of an ``nn.Sequential`` of ``nn.Linear`` layers with
        ``nn.ReLU`` between them; anything else is refused, naming the layer."""
        import torch.nn as nn
        mods = list(module.children()) if isinstance(module, nn.Sequential) else [module]
        layers = []
        expect_linear = True
        for i, m in enumerate(mods):
            if isinstance(m, nn.Linear) and expect_linear:
                w = m.weight.detach().cpu().numpy()
                b = m.bias.detach().cpu().numpy() if m.bias is not None else np.zeros(w.shape[0], np.float32)
                layers.append((w, b))
                expect_linear = False
            elif isinstance(m, nn.ReLU) and not expect_linear and i != len(mods) - 1:
                expect_linear = True
            else:
                raise DataError(
                    f"layer {i} ({type(m).__name__}) is not supported: only Linear layers with ReLU between them",
                    f"module[{i}]",
                )
        if expect_linear:
            raise DataError("the module must end with a Linear layer", "module")
        return cls.from_layers(layers)
