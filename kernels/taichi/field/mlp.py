"""Per-sample MLP layers of the staged pass, render and query: forward with the layer inputs kept
in per-sample scratch, the hand-written backward into per-sample deltas, and the staged pass's
weight-gradient reduction per (object, tile of samples). (The fused pass's block-tiled layers are
`block_mlp`.) Flat parameter layout: `kernels.spec.mlp_layer_offsets`; float64 twin:
`kernels.reference.mlp`.

Measured on the 2-core CPU: the 64-wide loops stay runtime loops (unrolling them cost ~90 s of cold
compile and ran slower); only layers of fan-in or fan-out <= 4 and the register blocks are
unrolled with ti.static.
"""
import dataclasses
import functools
import typing

import taichi as ti

from kernels.spec import mlp_layer_offsets
from kernels.taichi.field.common import point_funcs
from kernels.taichi.field.scratch import scratch_access


@dataclasses.dataclass(frozen=True)
class MlpLayout:
    """Compile-time description of one MLP: parameter offsets and scratch columns (staged pass, render, query)."""

    layers: tuple  # (weight_offset, bias_offset, fan_in, fan_out) per layer
    input_columns: tuple  # first scratch column (activation array) of each layer's input
    delta_columns: tuple  # first scratch column (delta array) of each layer's output delta
    activation_width: int
    delta_width: int

    @staticmethod
    def of(widths: tuple[int, ...]) -> "MlpLayout":
        layers = mlp_layer_offsets(widths)
        input_columns, column = [], 0
        for layer in layers:
            input_columns.append(column)
            column += layer[2]
        delta_columns, delta_column = [], 0
        for layer in layers:
            delta_columns.append(delta_column)
            delta_column += layer[3]
        return MlpLayout(layers, tuple(input_columns), tuple(delta_columns), column, delta_column)


class SampleMlp(typing.NamedTuple):
    forward: typing.Callable
    """(params: template, slot, act: template, ks, n, layout: template) -> (sigmoid(out), sigmoid(-out));
    the input (embedding) must already be in columns [0, fan_in) of `act`."""
    backward: typing.Callable
    """(params: template, slot, act: template, delta: template, ks, n, layout: template, d_pre_out)
    -> dL/d input; every layer's delta goes into the delta scratch."""
    zero_deltas: typing.Callable
    """(delta: template, ks, n, layout: template)."""


@functools.lru_cache(maxsize=None)
def sample_mlp(dt, feature_major: bool, mlp_block: int) -> SampleMlp:
    """`mlp_block` outputs per pass of a hidden layer (inputs per pass of its backward): each input
    is loaded once per block of outputs instead of once per output."""
    sget, sset = scratch_access(dt, feature_major)
    sigmoid = point_funcs(dt).sigmoid
    zero = 0.0

    @ti.func
    def layer_pre(params: ti.template(), slot, act: ti.template(), ks, n, layout: ti.template(),
                  layer: ti.template(), j):
        """b_j + sum_i W[j, i] * input_i of `layer` (input read from the activation scratch)."""
        w_off, b_off, fan_in, _ = ti.static(layout.layers[layer])
        col = ti.static(layout.input_columns[layer])
        acc = params[slot, b_off + j]
        row = w_off + j * fan_in
        if ti.static(fan_in <= 4):
            for i in ti.static(range(fan_in)):
                acc += params[slot, row + i] * sget(act, ks, n, col + i)
        else:
            for i in range(fan_in):
                acc += params[slot, row + i] * sget(act, ks, n, col + i)
        return acc

    @ti.func
    def forward(params: ti.template(), slot, act: ti.template(), ks, n, layout: ti.template()):
        num_layers = ti.static(len(layout.layers))
        for layer in ti.static(range(num_layers - 1)):
            w_off, b_off, fan_in, fan_out = ti.static(layout.layers[layer])
            in_col = ti.static(layout.input_columns[layer])
            out_col = ti.static(layout.input_columns[layer + 1])
            if ti.static(fan_out % mlp_block == 0):
                for jb in range(fan_out // mlp_block):
                    acc = ti.Vector([params[slot, b_off + jb * mlp_block + q] for q in ti.static(range(mlp_block))])
                    if ti.static(fan_in <= 4):
                        for i in ti.static(range(fan_in)):
                            a = sget(act, ks, n, in_col + i)
                            for q in ti.static(range(mlp_block)):
                                acc[q] += params[slot, w_off + (jb * mlp_block + q) * fan_in + i] * a
                    else:
                        for i in range(fan_in):
                            a = sget(act, ks, n, in_col + i)
                            for q in ti.static(range(mlp_block)):
                                acc[q] += params[slot, w_off + (jb * mlp_block + q) * fan_in + i] * a
                    for q in ti.static(range(mlp_block)):
                        sset(act, ks, n, out_col + jb * mlp_block + q, ti.max(acc[q], 0.0))
            else:
                for j in range(fan_out):
                    sset(act, ks, n, out_col + j,
                         ti.max(layer_pre(params, slot, act, ks, n, layout, layer, j), 0.0))
        last = ti.static(num_layers - 1)
        out_width = ti.static(layout.layers[last][3])
        out = ti.Vector([zero] * out_width, dt=dt)
        complement = ti.Vector([zero] * out_width, dt=dt)
        for m in ti.static(range(out_width)):
            pre = layer_pre(params, slot, act, ks, n, layout, last, m)
            out[m] = sigmoid(pre)
            complement[m] = sigmoid(-pre)
        return out, complement

    @ti.func
    def backward(params: ti.template(), slot, act: ti.template(), delta: ti.template(), ks, n,
                 layout: ti.template(), d_pre_out):
        num_layers = ti.static(len(layout.layers))
        last = ti.static(num_layers - 1)
        for m in ti.static(range(layout.layers[last][3])):
            sset(delta, ks, n, ti.static(layout.delta_columns[last]) + m, d_pre_out[m])
        for layer_rev in ti.static(range(num_layers - 1)):
            layer = ti.static(num_layers - 1 - layer_rev)  # propagate delta of `layer` to layer - 1
            w_off, _, fan_in, fan_out = ti.static(layout.layers[layer])
            in_col = ti.static(layout.input_columns[layer])
            out_delta_col = ti.static(layout.delta_columns[layer])
            prev_delta_col = ti.static(layout.delta_columns[layer - 1])
            if ti.static(fan_out > 4 and fan_in % mlp_block == 0):
                # `mlp_block` inputs per pass: each output delta is loaded once per mlp_block
                for ib in range(fan_in // mlp_block):
                    acc = ti.Vector([zero] * mlp_block, dt=dt)
                    for j in range(fan_out):
                        d = sget(delta, ks, n, out_delta_col + j)
                        for q in ti.static(range(mlp_block)):
                            acc[q] += params[slot, w_off + j * fan_in + ib * mlp_block + q] * d
                    for q in ti.static(range(mlp_block)):
                        i = ib * mlp_block + q
                        active = sget(act, ks, n, in_col + i) > 0.0
                        sset(delta, ks, n, prev_delta_col + i, acc[q] if active else ti.cast(zero, dt))
            else:
                for i in range(fan_in):
                    acc = ti.cast(zero, dt)
                    if ti.static(fan_out <= 4):
                        for j in ti.static(range(fan_out)):
                            acc += params[slot, w_off + j * fan_in + i] * sget(delta, ks, n, out_delta_col + j)
                    else:
                        for j in range(fan_out):
                            acc += params[slot, w_off + j * fan_in + i] * sget(delta, ks, n, out_delta_col + j)
                    active = sget(act, ks, n, in_col + i) > 0.0
                    sset(delta, ks, n, prev_delta_col + i, acc if active else ti.cast(zero, dt))
        w_off0, _, fan_in0, fan_out0 = ti.static(layout.layers[0])
        d_input = ti.Vector([zero] * fan_in0, dt=dt)
        for j in range(fan_out0):
            d = sget(delta, ks, n, j)
            for q in ti.static(range(fan_in0)):
                d_input[q] += params[slot, w_off0 + j * fan_in0 + q] * d
        return d_input

    @ti.func
    def zero_deltas(delta: ti.template(), ks, n, layout: ti.template()):
        for f in range(layout.delta_width):
            sset(delta, ks, n, f, ti.cast(zero, dt))

    return SampleMlp(forward, backward, zero_deltas)


@functools.lru_cache(maxsize=None)
def weight_gradient_reduction(dt, feature_major: bool, tile: int, interleaved: bool, register_block: int):
    """ti.func (grad: template, slots: template, act: template, delta: template, layout: template,
    batch, n_total, tiles): every weight and bias gradient of one MLP, summed per (object, tile of
    samples) in registers and added with one atomic per (tile, parameter). A thread owns a
    register_block x 2 register_block block of W over one tile."""
    sget, _ = scratch_access(dt, feature_major)
    block = register_block
    zero = 0.0

    @ti.func
    def tile_samples(t, tiles, n_total):
        """(first sample, stride, count) of reduction tile t of `tiles`. Contiguous tiles on
        CPU (a core streams one range); interleaved on CUDA, where consecutive threads of a warp
        own consecutive tiles and so read consecutive samples (coalesced, feature-major)."""
        start, stride, count = 0, 1, 0
        if ti.static(interleaved):
            start, stride = t, tiles
            count = (n_total - t + tiles - 1) // tiles
        else:
            start = t * tile
            count = ti.max(ti.min(tile, n_total - start), 0)
        return start, stride, count

    @ti.func
    def reduce_weight_gradients(grad: ti.template(), slots: ti.template(), act: ti.template(),
                                delta: ti.template(), layout: ti.template(), batch, n_total, tiles):
        # A thread owns a (rows_per x cols_per) block of W over one tile: per sample it loads
        # rows_per deltas and cols_per inputs for rows_per * cols_per multiply-adds.
        for layer in ti.static(range(len(layout.layers))):
            w_off, b_off, fan_in, fan_out = ti.static(layout.layers[layer])
            in_col = ti.static(layout.input_columns[layer])
            d_col = ti.static(layout.delta_columns[layer])
            rows_per = ti.static(block if fan_out % block == 0 else fan_out)
            cols_per = ti.static(2 * block if fan_in % (2 * block) == 0 else fan_in)
            for b, jb, ib, t in ti.ndrange(batch, fan_out // rows_per, fan_in // cols_per, tiles):
                start, stride, count = tile_samples(t, tiles, n_total)
                acc = ti.Matrix([[zero] * cols_per for _ in range(rows_per)], dt=dt)
                for it in range(count):
                    n = start + it * stride
                    d = ti.Vector([sget(delta, b, n, d_col + jb * rows_per + q) for q in ti.static(range(rows_per))])
                    a = ti.Vector([sget(act, b, n, in_col + ib * cols_per + c) for c in ti.static(range(cols_per))])
                    for q, c in ti.static(ti.ndrange(rows_per, cols_per)):
                        acc[q, c] += d[q] * a[c]
                slot = slots[b]
                for q, c in ti.static(ti.ndrange(rows_per, cols_per)):
                    ti.atomic_add(grad[slot, w_off + (jb * rows_per + q) * fan_in + ib * cols_per + c], acc[q, c])
            for b, jb, t in ti.ndrange(batch, fan_out // rows_per, tiles):
                start, stride, count = tile_samples(t, tiles, n_total)
                acc = ti.Vector([zero] * rows_per, dt=dt)
                for it in range(count):
                    n = start + it * stride
                    for q in ti.static(range(rows_per)):
                        acc[q] += sget(delta, b, n, d_col + jb * rows_per + q)
                for q in ti.static(range(rows_per)):
                    ti.atomic_add(grad[slots[b], b_off + jb * rows_per + q], acc[q])

    return reduce_weight_gradients
