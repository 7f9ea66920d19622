#!/usr/bin/env python3
"""Convert a PyTorch Q network into opesel's network format (`opesel policy upload --format opesel`).

The network must be an ``nn.Sequential`` of ``Linear`` layers with a ``ReLU`` after every one but
the last (features in, one Q-value per action out); opesel's policy is its greedy action.

    python3 tools/torch_to_opesel.py model.pt q.opesel          # a whole pickled nn.Sequential
    python3 tools/torch_to_opesel.py --from-json layers.json q.opesel

``--from-json`` reads ``[{"weight": [[...], ...], "bias": [...]}, ...]``, one entry per Linear
layer with PyTorch's ``weight`` layout (out_features x in_features); it needs no PyTorch and is
what the project's tests use. The output layout (see ``ope/src/nn/bytes.rs``), little-endian:
magic ``OPNN``, u32 format version 1, u32 number of widths, the u32 widths (input first), every
layer's weights as an in x out row-major f32 block followed by its f32 biases, then the FNV-1a 64
checksum of everything before it.
"""

import json
import struct
import sys

FORMAT_VERSION = 1


def fnv1a64(data):
    h = 0xCBF29CE484222325
    for b in data:
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def encode(layers):
    """Bytes of the MLP whose Linear layers are ``layers``: (weight[out][in], bias[out]) pairs."""
    if not layers:
        raise ValueError("a network needs at least one Linear layer")
    widths = [len(layers[0][0][0])]
    for i, (weight, bias) in enumerate(layers):
        n_out, n_in = len(weight), len(weight[0]) if weight else 0
        if n_in != widths[-1]:
            raise ValueError(f"layer {i} takes {n_in} inputs, the previous layer gives {widths[-1]}")
        if any(len(row) != n_in for row in weight) or len(bias) != n_out:
            raise ValueError(f"layer {i}: ragged weight or bias of the wrong length")
        widths.append(n_out)
    out = bytearray(b"OPNN")
    out += struct.pack("<II", FORMAT_VERSION, len(widths))
    out += struct.pack(f"<{len(widths)}I", *widths)
    for weight, bias in layers:
        n_out, n_in = len(weight), len(weight[0])
        # opesel stores W as in x out (a batch forward is X . W): PyTorch's weight transposed.
        out += struct.pack(f"<{n_in * n_out}f", *(weight[o][i] for i in range(n_in) for o in range(n_out)))
        out += struct.pack(f"<{n_out}f", *bias)
    out += struct.pack("<Q", fnv1a64(out))
    return bytes(out)


def layers_of_sequential(model):
    """The (weight, bias) lists of an nn.Sequential of Linear/ReLU, checking its structure."""
    import torch.nn as nn

    modules = list(model.children()) if isinstance(model, nn.Sequential) else None
    if modules is None:
        raise ValueError("expected an nn.Sequential")
    layers = []
    for pos, m in enumerate(modules):
        expect_linear = pos % 2 == 0
        if expect_linear and isinstance(m, nn.Linear):
            w = m.weight.detach().cpu().double().tolist()
            b = m.bias.detach().cpu().double().tolist() if m.bias is not None else [0.0] * len(w)
            layers.append((w, b))
        elif not expect_linear and isinstance(m, nn.ReLU):
            continue
        else:
            want = "Linear" if expect_linear else "ReLU"
            raise ValueError(f"module {pos} is {type(m).__name__}, expected {want} (Linear, ReLU, Linear, ...)")
    if len(modules) % 2 == 0:
        raise ValueError("the last module must be a Linear layer (opesel's output layer is linear)")
    return layers


def main(argv):
    try:
        if len(argv) == 4 and argv[1] == "--from-json":
            with open(argv[2]) as f:
                spec = json.load(f)
            layers = [(layer["weight"], layer["bias"]) for layer in spec]
            target = argv[3]
        elif len(argv) == 3:
            import torch

            layers = layers_of_sequential(torch.load(argv[1], weights_only=False, map_location="cpu"))
            target = argv[2]
        else:
            print(__doc__, file=sys.stderr)
            return 2
        data = encode(layers)
    except (ValueError, KeyError, TypeError, IndexError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    with open(target, "wb") as f:
        f.write(data)
    print(f"wrote {target}: widths {[len(layers[0][0][0])] + [len(w) for w, _ in layers]}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
