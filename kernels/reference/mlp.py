"""Float64 reference of the object MLPs: ReLU hidden layers, sigmoid output, flat parameter vectors.

Flat layout (kernels/spec.py): per layer W[out, in] row-major, then b[out].
"""
from __future__ import annotations

import numpy as np

from kernels.spec import mlp_layer_offsets


def unpack(flat: np.ndarray, widths: tuple[int, ...]) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(W [out, in], b [out])] views of one flat MLP vector."""
    flat = np.asarray(flat, dtype=np.float64)
    return [(flat[w:w + fan_in * fan_out].reshape(fan_out, fan_in), flat[b:b + fan_out])
            for w, b, fan_in, fan_out in mlp_layer_offsets(widths)]


def sigmoid(x: np.ndarray) -> np.ndarray:
    return np.exp(-np.logaddexp(0.0, -x))  # 1 / (1 + e^-x) without overflow warnings


def forward(flat: np.ndarray, widths: tuple[int, ...], x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Output [P, out] and the input of every layer (x, h1, h2, ...), kept for `backward`."""
    layers = unpack(flat, widths)
    inputs, h = [], np.asarray(x, dtype=np.float64)
    for index, (weight, bias) in enumerate(layers):
        inputs.append(h)
        pre = h @ weight.T + bias
        h = sigmoid(pre) if index == len(layers) - 1 else np.maximum(pre, 0.0)
    return h, inputs


def backward(flat: np.ndarray, widths: tuple[int, ...], inputs: list[np.ndarray], output: np.ndarray,
             d_output: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """(d_flat [n], d_x [P, in], output-delta of every layer) for the loss gradient d_output [P, out]."""
    layers = unpack(flat, widths)
    d_flat = np.zeros(np.asarray(flat).shape[0], dtype=np.float64)
    delta = d_output * output * (1.0 - output)
    deltas = [None] * len(layers)
    for index in range(len(layers) - 1, -1, -1):
        weight_offset, bias_offset, fan_in, fan_out = mlp_layer_offsets(widths)[index]
        deltas[index] = delta
        d_flat[weight_offset:weight_offset + fan_in * fan_out] = (delta.T @ inputs[index]).ravel()
        d_flat[bias_offset:bias_offset + fan_out] = delta.sum(axis=0)
        d_input = delta @ layers[index][0]
        if index > 0:
            delta = d_input * (inputs[index] > 0.0)
    return d_flat, d_input, deltas
