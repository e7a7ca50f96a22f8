"""MLP layers of the fused training pass: each layer over a chunk of samples as a register-tiled
block matrix product in block memory (forward, backward to the layer input, and the weight-gradient
accumulation W += delta^T input, b += column sums of delta), and the compile-time plan of where they
live."""
import functools
import math
import typing

import taichi as ti

from kernels.spec import mlp_layer_offsets
from kernels.taichi.field.block import BlockMemory


class Tiling(typing.NamedTuple):
    """Compile-time split of a rows x cols product over a block's threads: tiles of
    tile_rows x tile_cols outputs held in registers; a tile's columns are interleaved
    (col, col + col_tiles, ...) so that the lanes of a warp hit distinct shared-memory banks."""

    rows: int
    cols: int
    tile_rows: int
    tile_cols: int

    @property
    def col_tiles(self) -> int:
        return self.cols // self.tile_cols

    @property
    def tiles(self) -> int:
        return (self.rows // self.tile_rows) * self.col_tiles

    @staticmethod
    def of(rows: int, cols: int, inner: int, threads: int) -> "Tiling":
        """The tile shape (each side <= 8, dividing the product) that minimises the busiest thread's
        cost over `inner` steps: multiply-adds plus 4 per operand load (a shared-memory load issues
        at a quarter of the FMA rate), plus 4 per output written. Short products get small tiles,
        which also keeps the unrolled code (and the compile) small; ties go to the larger tile."""
        best = None
        for tile_rows in (d for d in range(1, 9) if rows % d == 0):
            for tile_cols in (d for d in range(1, 9) if cols % d == 0):
                area = tile_rows * tile_cols
                rounds = math.ceil((rows // tile_rows) * (cols // tile_cols) / threads)
                cost = rounds * (inner * (area + 4 * (tile_rows + tile_cols)) + 4 * area)
                key = (cost, -area)
                if best is None or key < best[0]:
                    best = (key, Tiling(rows, cols, tile_rows, tile_cols))
        return best[1]


class SampleRows(typing.NamedTuple):
    """A [chunk samples x width] region of block memory, `stride` scalars per sample (an odd
    stride for layer inputs, so that a warp's rows start in distinct banks)."""

    offset: int
    stride: int
    width: int


class MlpPlan(typing.NamedTuple):
    """Where one MLP lives in block memory and how its products are tiled (tuples, unlike
    dataclasses, pass through ti.static)."""

    layers: tuple  # (weight_offset, bias_offset, fan_in, fan_out) in the params row
    rows: tuple  # SampleRows per layer input (embedding, hidden layers), then the output
    weights: tuple  # (weight offset, row stride, bias offset) of each layer's block-memory copy
    gradient: int  # offset of the gradient accumulator (params-row layout)
    size: int  # parameters
    forward: tuple  # Tiling per layer of output = input @ W^T    (chunk x fan_out)
    backward: tuple  # Tiling per layer of input delta = delta @ W (chunk x fan_in)
    reduction: tuple  # Tiling per layer of dW += delta^T input (fan_out x fan_in; db: one output a thread)

    @staticmethod
    def of(widths: tuple[int, ...], samples: int, threads: int, take: typing.Callable[[int], int]) -> "MlpPlan":
        """The plan of an MLP of `widths` over chunks of `samples`, its regions allocated by
        `take(scalars) -> offset` in order: layer inputs and output, weights, gradient."""
        layers = mlp_layer_offsets(widths)
        rows = [SampleRows(take(samples * _odd_stride(w)), _odd_stride(w), w) for w in widths[:-1]]
        rows.append(SampleRows(take(samples * widths[-1]), widths[-1], widths[-1]))
        weights = []
        for _, _, fan_in, fan_out in layers:
            stride = fan_in if fan_in % 2 else fan_in + 1  # odd: a warp's rows start in distinct banks
            weights.append((take(fan_out * stride), stride, take(fan_out)))
        size = layers[-1][1] + layers[-1][3]
        return MlpPlan(
            layers, tuple(rows), tuple(weights), take(size), size,
            tuple(Tiling.of(samples, fan_out, fan_in, threads) for _, _, fan_in, fan_out in layers),
            tuple(Tiling.of(samples, fan_in, fan_out, threads) for _, _, fan_in, fan_out in layers),
            tuple(Tiling.of(fan_out, fan_in, samples, threads) for _, _, fan_in, fan_out in layers))


def _odd_stride(width: int) -> int:
    """Smallest odd stride >= width: rows that start in different banks."""
    return width + 1 if width % 2 == 0 else width


class BlockProducts(typing.NamedTuple):
    """ti.funcs (mem: template, blk, tid, mlp: template MlpPlan, layer: template), one thread's share."""

    forward: typing.Callable
    backward: typing.Callable
    reduce: typing.Callable
    load_weights: typing.Callable
    """(mem, blk, tid, mlp, params: template, slot): weights into block memory (rows padded to an
    odd stride) and the gradient accumulator to 0."""
    flush: typing.Callable
    """(mem, blk, tid, mlp, grad: template, slot): the accumulated gradient into row `slot` of `grad`."""


@functools.lru_cache(maxsize=None)
def block_products(dt, memory: BlockMemory, chunk: int) -> BlockProducts:
    """The products of one block of `memory.threads` threads over chunks of `chunk` samples."""
    threads, mget, mset, rounds = memory.threads, memory.get, memory.set, memory.rounds
    zero = 0.0

    @ti.func
    def forward_product(mem: ti.template(), blk, tid, mlp: ti.template(), layer: ti.template()):
        """rows[layer + 1] = rows[layer] @ W^T + b, ReLU on hidden layers (the output stays a
        pre-activation)."""
        fan_in = ti.static(mlp.layers[layer][2])
        w_mem, w_stride, b_mem = ti.static(mlp.weights[layer])
        src, dst, tiling = ti.static(mlp.rows[layer], mlp.rows[layer + 1], mlp.forward[layer])
        tr, tc, ct = ti.static(tiling.tile_rows, tiling.tile_cols, tiling.col_tiles)
        for k in range(rounds(tiling.tiles, tid)):
            e = tid + k * threads
            row0 = (e // ct) * tr
            col0 = e % ct
            acc = ti.Matrix([[zero] * tc for _ in range(tr)], dt=dt)
            for i in range(fan_in):
                a = ti.Vector([mget(mem, blk, src.offset + (row0 + u) * src.stride + i)
                               for u in ti.static(range(tr))], dt=dt)
                w = ti.Vector([mget(mem, blk, w_mem + (col0 + ct * q) * w_stride + i)
                               for q in ti.static(range(tc))], dt=dt)
                for u in ti.static(range(tr)):
                    for q in ti.static(range(tc)):
                        acc[u, q] += a[u] * w[q]
            for u in ti.static(range(tr)):
                for q in ti.static(range(tc)):
                    j = col0 + ct * q
                    value = acc[u, q] + mget(mem, blk, b_mem + j)
                    if ti.static(layer + 1 < len(mlp.layers)):
                        value = ti.max(value, 0.0)
                    mset(mem, blk, dst.offset + (row0 + u) * dst.stride + j, value)

    @ti.func
    def backward_product(mem: ti.template(), blk, tid, mlp: ti.template(), layer: ti.template()):
        """rows[layer] <- rows[layer + 1] (the output delta) @ W, in place: masked by the ReLU of
        the hidden input it overwrites; for layer 0 the embedding gradient."""
        fan_out = ti.static(mlp.layers[layer][3])
        w_mem, w_stride, _ = ti.static(mlp.weights[layer])
        src, dst, tiling = ti.static(mlp.rows[layer + 1], mlp.rows[layer], mlp.backward[layer])
        tr, tc, ct = ti.static(tiling.tile_rows, tiling.tile_cols, tiling.col_tiles)
        for k in range(rounds(tiling.tiles, tid)):
            e = tid + k * threads
            row0 = (e // ct) * tr
            col0 = e % ct
            acc = ti.Matrix([[zero] * tc for _ in range(tr)], dt=dt)
            for j in range(fan_out):
                d = ti.Vector([mget(mem, blk, src.offset + (row0 + u) * src.stride + j)
                               for u in ti.static(range(tr))], dt=dt)
                w = ti.Vector([mget(mem, blk, w_mem + j * w_stride + col0 + ct * q)
                               for q in ti.static(range(tc))], dt=dt)
                for u in ti.static(range(tr)):
                    for q in ti.static(range(tc)):
                        acc[u, q] += d[u] * w[q]
            for u in ti.static(range(tr)):
                for q in ti.static(range(tc)):
                    address = dst.offset + (row0 + u) * dst.stride + col0 + ct * q
                    value = acc[u, q]
                    if ti.static(layer > 0):
                        if mget(mem, blk, address) <= 0.0:
                            value = 0.0
                    mset(mem, blk, address, value)

    @ti.func
    def reduce_product(mem: ti.template(), blk, tid, mlp: ti.template(), layer: ti.template()):
        """Gradient accumulators of W += delta^T input and b += sum of delta over the chunk's
        samples (each tile of W and each bias has one owner: no atomics). The bias is a separate
        loop so that W's tiles divide fan_out x fan_in exactly (64 x 65 tiled unevenly)."""
        w_off, b_off, fan_in, fan_out = ti.static(mlp.layers[layer])
        delta, inputs, tiling = ti.static(mlp.rows[layer + 1], mlp.rows[layer], mlp.reduction[layer])
        tr, tc, ct = ti.static(tiling.tile_rows, tiling.tile_cols, tiling.col_tiles)
        for k in range(rounds(tiling.tiles, tid)):
            e = tid + k * threads
            row0 = (e // ct) * tr
            col0 = e % ct
            acc = ti.Matrix([[zero] * tc for _ in range(tr)], dt=dt)
            for n in range(chunk):
                d = ti.Vector([mget(mem, blk, delta.offset + n * delta.stride + row0 + u)
                               for u in ti.static(range(tr))], dt=dt)
                a = ti.Vector([mget(mem, blk, inputs.offset + n * inputs.stride + col0 + ct * q)
                               for q in ti.static(range(tc))], dt=dt)
                for u in ti.static(range(tr)):
                    for q in ti.static(range(tc)):
                        acc[u, q] += d[u] * a[q]
            for u in ti.static(range(tr)):
                for q in ti.static(range(tc)):
                    address = mlp.gradient + w_off + (row0 + u) * fan_in + col0 + ct * q
                    mset(mem, blk, address, mget(mem, blk, address) + acc[u, q])
        for k in range(rounds(fan_out, tid)):
            j = tid + k * threads
            acc = ti.cast(zero, dt)
            for n in range(chunk):
                acc += mget(mem, blk, delta.offset + n * delta.stride + j)
            mset(mem, blk, mlp.gradient + b_off + j, mget(mem, blk, mlp.gradient + b_off + j) + acc)

    @ti.func
    def load_weights(mem: ti.template(), blk, tid, mlp: ti.template(), params: ti.template(), slot):
        for layer in ti.static(range(len(mlp.layers))):
            w_off, b_off, fan_in, fan_out = ti.static(mlp.layers[layer])
            w_mem, w_stride, b_mem = ti.static(mlp.weights[layer])
            for k in range(rounds(fan_out * fan_in, tid)):
                e = tid + k * threads
                j = e // fan_in
                mset(mem, blk, w_mem + j * w_stride + e - j * fan_in, params[slot, w_off + e])
            for k in range(rounds(fan_out, tid)):
                j = tid + k * threads
                mset(mem, blk, b_mem + j, params[slot, b_off + j])
        for k in range(rounds(mlp.size, tid)):
            mset(mem, blk, mlp.gradient + tid + k * threads, 0.0)

    @ti.func
    def flush(mem: ti.template(), blk, tid, mlp: ti.template(), grad: ti.template(), slot):
        for k in range(rounds(mlp.size, tid)):
            q = tid + k * threads
            ti.atomic_add(grad[slot, q], mget(mem, blk, mlp.gradient + q))

    return BlockProducts(forward_product, backward_product, reduce_product, load_weights, flush)
