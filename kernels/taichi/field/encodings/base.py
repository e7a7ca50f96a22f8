"""The interface between a point encoding and the passes that use it.

An encoding maps a cube point x of object `slot` to an embedding of `width` scalars, the fan-in of
both MLPs, from that object's row of encoding parameters (the "grid" rows of `ObjectModels`,
`spec.grid_size` scalars each; kernels/spec.py gives their layout). Both training passes, render,
query and embed consume only this interface:

* `embed(params: template, slot, x) -> ti.Vector[width]` (ti.func): the embedding;
* `backward(grad: template, slot, x, d_emb)` (ti.func): adds d_emb . d embed / d params to row
  `slot` of `grad` (atomics: many samples share parameters); a no-op for parameters that are not
  trained (the frequency encoding's fixed frame);
* `block_scalars(threads)` and `block(memory, offset)`: the variant the fused pass runs inside one
  block (see `BlockEncoding`). The default takes no block memory and calls `embed`/`backward`;
  an encoding whose gradients should meet in block memory before one flush per block (the coarse
  levels of a grid on CUDA) overrides these two.

Every ti.func is built once per (spec, dtype) in the encoding's constructor (closures over the
compile-time sizes). A new encoding is one module defining a subclass, a line in
`kernels.taichi.field.encodings.ENCODINGS`, its sizes in `kernels/spec.py`, and its float64 twin
in `kernels/reference/encoding.py` (docs/kernels.md).
"""
import typing

import taichi as ti

from kernels.spec import ModelSpec
from kernels.taichi.field.block import BlockMemory


class BlockEncoding(typing.NamedTuple):
    """An encoding inside one block of the fused pass (one object per block).

    `scalars` of block memory start at the offset given to `Encoding.block`; the fused pass calls
    `setup` once before a block's first chunk and `flush` once after its last, each on every
    thread `tid` of the block (with a barrier after), and `embed`/`backward` per valid sample."""

    scalars: int
    setup: typing.Callable
    """(mem: template, blk, tid, params: template, slot)."""
    embed: typing.Callable
    """(mem: template, blk, params: template, slot, x) -> ti.Vector[width]."""
    backward: typing.Callable
    """(mem: template, blk, grad: template, slot, x, d_emb)."""
    flush: typing.Callable
    """(mem: template, blk, tid, grad: template, slot)."""


class Encoding:
    """The Taichi side of one point encoding for one (spec, float type); see the module docstring."""

    name = ""
    """The `ModelSpec.encoding` value this class implements."""

    def __init__(self, spec: ModelSpec, dt):
        self.spec, self.dt = spec, dt
        self.width = spec.embedding_width
        self.embed = None
        self.backward = None

    def block_scalars(self, threads: int) -> int:
        """Block memory (scalars) one `block` variant takes, for blocks of `threads` threads."""
        return 0

    def block(self, memory: BlockMemory, offset: int) -> BlockEncoding:
        """The fused pass's variant, its block memory at [offset, offset + block_scalars)."""
        embed, backward = self.embed, self.backward

        @ti.func
        def setup(mem: ti.template(), blk, tid, params: ti.template(), slot):
            pass

        @ti.func
        def block_embed(mem: ti.template(), blk, params: ti.template(), slot, x):
            return embed(params, slot, x)

        @ti.func
        def block_backward(mem: ti.template(), blk, grad: ti.template(), slot, x, d_emb):
            backward(grad, slot, x, d_emb)

        @ti.func
        def flush(mem: ti.template(), blk, tid, grad: ti.template(), slot):
            pass

        return BlockEncoding(0, setup, block_embed, block_backward, flush)
