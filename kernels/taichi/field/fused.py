"""The fused training pass (the default for object-size MLPs on the CPU; on CUDA wherever its block
plan fits the 48 KB of shared memory that Taichi can give a kernel, `TAICHI_SHARED_LIMIT_BYTES`:
not the object model's 87 KB plan, which trains with the staged pass there).

A launch has `blocks` blocks of `threads` threads; the batch's work items (chunks of `rays` rays
of one object, 56 samples by default) are cut into `blocks` contiguous ranges of equal length, so
every block finishes within one chunk of the others whatever the number of objects (on CUDA,
`blocks` = the blocks resident at once: multiprocessors x blocks that fit one). A block loads an
object's weights into its memory when its range enters the object and flushes the object's
gradients when it leaves (once or twice per block). Per chunk, between barriers: embeddings, every
MLP layer as a register-tiled block matrix product (`block_mlp`), sigmoids, per-ray compositing and
losses, then per layer the weight gradient (W += delta^T input, b += sum of delta) into the block's
accumulators and the input delta in place of the input (ReLU-masked), and the encodings' backward
(grid gradients: atomics, unless the encoding's block variant accumulates them in block memory).
Activations never leave block memory (`block`): CUDA shared memory, or on the CPU a scratch row
per block with the block's threads run one after another between barriers (the same code, so the
CPU tests check the CUDA algorithm, object changes inside a block included).

On CUDA the plan is checked against the card and against Taichi (`shared_memory_verdict`, limits
read from the driver: `runtime.cuda_limits`): a plan over 48 KB falls back to the staged pass with
the reason (build_kernels). The default plan takes 87 KB (f32).

Measured on the 2-core CPU (`python tools/benchmark.py kernels --backend cpu --objects 4 --rays
1024 --repeats 15 [--training staged]`, f32, load ~4 from other jobs, three interleaved pairs):
median 122-162 ms per step (0.35-0.47 M samples/s) vs 191-194 ms (0.30 M samples/s) for the staged
pass. Its cold compile is slow: ~2 min on the GPU machine, 2-4 min on the 2-core CPU (7 min for a
vMAP-size MLP). CUDA validation: `tests/kernels/test_taichi_fused_cuda.py` (also under
compute-sanitizer, `tools/device_checks.sh sanitize`) and `tools/benchmark.py kernels --training fused`.
"""
import collections
import dataclasses
import functools
import math
import os
import typing

import taichi as ti

from kernels.spec import ModelSpec
from kernels.taichi import runtime
from kernels.taichi.field.block import block_memory
from kernels.taichi.field.block_mlp import MlpPlan, block_products
from kernels.taichi.field.common import array_types, point_funcs
from kernels.taichi.field.compositing import compositing
from kernels.taichi.field.encodings import build_encoding
from kernels.taichi.field.scratch import Buffers

_TrainArrays = collections.namedtuple("_TrainArrays", (
    "grids", "mlps", "world_to_cube", "grad_grids", "grad_mlps", "slots", "ray_origin", "ray_dir", "sample_t",
    "target_rgb", "target_depth", "target_mask", "ray_weight", "terms", "object_weight", "ray_out"))
"""The training kernel's arrays, handed to its functions as one compile-time bundle ((geometry,
colour) pairs for grids, MLPs and their gradients)."""


class FusedOptions(typing.NamedTuple):
    """Compile-time options of the fused pass (build_kernels documents them)."""

    block_threads: int
    block_rays: int


@dataclasses.dataclass(frozen=True)
class BlockPlan:
    """Block memory of the fused training pass: one block trains `rays` rays (`samples` samples)
    of one object per pass with `threads` threads; CUDA shared memory, or a scratch row per block
    on the CPU. Offsets are in scalars."""

    threads: int
    rays: int
    samples: int
    mlps: tuple  # (geometry, colour) MlpPlan
    x: int  # [samples, 3] cube coordinates
    t: int  # [samples] ray parameter
    valid: int  # [samples] 1.0 where the ray is weighted and the sample inside the cube
    field: int  # [samples, 8] occupancy, rgb, 1 - occupancy, 1 - rgb
    ray_terms: int  # [rays, 4] loss terms of each ray of the pass
    terms: int  # [4] the block's share of the loss terms
    encodings: tuple  # (shape, colour) offset of each grid's encoding block memory
    size: int

    @staticmethod
    def of(spec: ModelSpec, threads: int, rays: int, encoding_scalars: int = 0) -> "BlockPlan":
        samples = rays * spec.samples_per_ray
        cursor = 0

        def take(count: int) -> int:
            nonlocal cursor
            start, cursor = cursor, cursor + count
            return start

        mlps = tuple(MlpPlan.of(widths, samples, threads, take) for widths in (spec.geometry_widths, spec.color_widths))
        x, t, valid, field, ray_terms, terms = (take(3 * samples), take(samples), take(samples), take(8 * samples),
                                                take(4 * rays), take(4))
        encodings = (take(encoding_scalars), take(encoding_scalars))
        return BlockPlan(threads, rays, samples, mlps, x, t, valid, field, ray_terms, terms, encodings, cursor)


def block_plan(spec: ModelSpec, dt, threads: int, rays: int) -> BlockPlan:
    """The plan of blocks of `threads` threads training `rays` rays per pass."""
    return BlockPlan.of(spec, threads, rays, build_encoding(spec, dt).block_scalars(threads))


TAICHI_SHARED_LIMIT_BYTES = 48 * 1024
"""The most shared memory a Taichi 1.7.4 CUDA kernel can use. Its code generator moves a
`SharedArray` over 48 KB into dynamic shared memory and records the size, but its kernel launcher
(taichi/runtime/cuda/kernel_launcher.cpp) launches every task with 0 bytes of dynamic shared memory,
so every access to such an array is out of bounds (measured on an H200: a one-kernel probe with an
88 640 B array raises CUDA_ERROR_ILLEGAL_ADDRESS and compute-sanitizer reports invalid __shared__
writes; the same probe at 48 000 B is exact). Cards allow more (227 KB per block on an H100)."""


def shared_memory_verdict(spec: ModelSpec, dt, options: FusedOptions, limits) -> tuple[int, str | None]:
    """(resident blocks per multiprocessor, None) if the fused pass's block plan for `spec` fits
    the CUDA device described by `limits` (`runtime.CudaLimits`) and Taichi's static shared
    memory (`TAICHI_SHARED_LIMIT_BYTES`), else (0, why not)."""
    plan = block_plan(spec, dt, options.block_threads, options.block_rays)
    block_bytes = plan.size * (4 if dt == ti.f32 else 8)
    if limits is None:
        return 0, "no CUDA driver answered the device-limit query"
    if options.block_threads > 1024:
        return 0, f"{options.block_threads} threads per block exceed CUDA's 1024"
    if block_bytes > TAICHI_SHARED_LIMIT_BYTES:
        return 0, (f"its block plan needs {block_bytes} B of shared memory per block ({options.block_threads} "
                   f"threads x {options.block_rays} rays); Taichi {'.'.join(map(str, ti.__version__))} gives a kernel "
                   f"at most {TAICHI_SHARED_LIMIT_BYTES} B (it launches larger arrays with none)")
    resident = limits.resident_blocks(block_bytes, options.block_threads)
    if resident < 1:
        return 0, (f"its block plan needs {block_bytes} B of shared memory per block ({options.block_threads} "
                   f"threads x {options.block_rays} rays); {limits.name} allows {limits.shared_per_block_optin} B")
    return resident, None


class FusedPass:
    """The fused pass of one (spec, float type, options); one Taichi kernel."""

    fused = True

    def __init__(self, spec: ModelSpec, dt, options: FusedOptions, shared: bool):
        self.spec, self.dtype, self.options = spec, dt, options
        self.shared = shared
        """Block memory in CUDA shared memory (else a scratch row per block, the same algorithm
        run thread by thread on the CPU)."""
        self.plan = block_plan(spec, dt, options.block_threads, options.block_rays)
        if shared:
            limits = runtime.cuda_limits()
            resident, reason = shared_memory_verdict(spec, dt, options, limits)
            if reason is not None:
                raise ValueError(f"the fused pass does not fit this CUDA device: {reason}; use fewer block_rays "
                                 f"or fused_training=False")
            self.target_blocks = limits.multiprocessors * resident
        else:
            self.target_blocks = 4 * (os.cpu_count() or 1)
        """Blocks per launch: on CUDA as many as are resident at once (multiprocessors x blocks
        that fit one), so the balanced ranges of `train_fused` finish together; 4 per CPU thread."""
        self.kernel = _build(spec, dt, self.plan, shared)

    def launch(self, buffers: Buffers, arrays: tuple, scalars: tuple, batch: int, rays: int) -> None:
        """One launch over `arrays` (the train_step arrays, then terms, object_weight, ray_out)."""
        items = batch * math.ceil(rays / self.plan.rays)
        blocks = max(1, min(items, self.target_blocks))
        # CUDA keeps block memory on chip; the CPU gives each block a scratch row.
        memory = buffers.get("block_memory", (1, 1) if self.shared else (blocks, self.plan.size))
        self.kernel(*arrays, memory, *scalars, blocks)


@functools.lru_cache(maxsize=None)
def fused_pass(spec: ModelSpec, dt, options: FusedOptions, shared: bool) -> FusedPass:
    """The fused pass, built once per (spec, float type, options, memory kind)."""
    return FusedPass(spec, dt, options, shared)


def _build(spec: ModelSpec, dt, plan: BlockPlan, shared: bool):  # noqa: C901 - the phases of one block
    width = spec.embedding_width
    num_samples = spec.samples_per_ray
    threads = plan.threads
    chunk_rays = plan.rays
    chunk = plan.samples
    mlps = plan.mlps
    memory = block_memory(dt, threads, shared)
    mget, mset, rounds = memory.get, memory.set, memory.rounds
    products = block_products(dt, memory, chunk)
    encoding = build_encoding(spec, dt)
    encodings = tuple(encoding.block(memory, offset) for offset in plan.encodings)  # shape, colour grid
    to_cube, inside, sigmoid = point_funcs(dt)
    rays_ = compositing(dt, num_samples, spec.rendered_depth)
    arr1, arr2, arr3, idx1 = array_types(dt)
    zero = 0.0
    depth = max(len(mlp.layers) for mlp in mlps)
    # one chunk's steps, a barrier after each; step k of the backward is layer (layers - 1 - k)
    phases = (("embed", 0), *(("forward", step) for step in range(depth)), ("field", 0), ("composite", 0),
              *(pass_ for step in range(depth) for pass_ in (("reduce", step), ("backward", step))),
              ("grid", 0))

    @ti.func
    def block_setup(mem: ti.template(), blk, tid, io: ti.template(), slot):
        """Weights into block memory, accumulators to 0, the encodings' block memory."""
        for m in ti.static(range(2)):
            products.load_weights(mem, blk, tid, mlps[m], io.mlps[m], slot)
        for k in range(rounds(4, tid)):
            mset(mem, blk, plan.terms + tid + k * threads, 0.0)
        for m in ti.static(range(2)):
            encodings[m].setup(mem, blk, tid, io.grids[m], slot)

    @ti.func
    def block_flush(mem: ti.template(), blk, tid, io: ti.template(), b, slot):
        for m in ti.static(range(2)):
            products.flush(mem, blk, tid, mlps[m], io.grad_mlps[m], slot)
        if tid == 0:
            for q in ti.static(range(4)):
                ti.atomic_add(io.terms[b, q], mget(mem, blk, plan.terms + q))
        for m in ti.static(range(2)):
            encodings[m].flush(mem, blk, tid, io.grad_grids[m], slot)

    @ti.func
    def embed_chunk(mem: ti.template(), blk, tid, io: ti.template(), b, slot, c, rays):
        """Per sample: position, validity (weighted ray, inside the cube) and both embeddings."""
        for k in range(rounds(chunk, tid)):
            n = tid + k * threads
            r = c * chunk_rays + n // num_samples
            s = n % num_samples
            t = ti.cast(zero, dt)
            valid = ti.cast(zero, dt)
            x = ti.Vector([zero, zero, zero], dt=dt)
            if r < rays:
                t = io.sample_t[b, r, s]
                if io.ray_weight[b, r] > 0.0:
                    p = ti.Vector([io.ray_origin[b, r, a] + t * io.ray_dir[b, r, a] for a in ti.static(range(3))])
                    x = to_cube(io.world_to_cube, slot, p)
                    if inside(x):
                        valid = 1.0
            mset(mem, blk, plan.t + n, t)
            mset(mem, blk, plan.valid + n, valid)
            for a in ti.static(range(3)):
                mset(mem, blk, plan.x + 3 * n + a, x[a])
            for m in ti.static(range(2)):
                rows = ti.static(mlps[m].rows[0])
                emb = ti.Vector([zero] * width, dt=dt)
                if valid > 0.0:
                    emb = encodings[m].embed(mem, blk, io.grids[m], slot, x)
                for q in ti.static(range(width)):
                    mset(mem, blk, rows.offset + n * rows.stride + q, emb[q])

    @ti.func
    def field_chunk(mem: ti.template(), blk, tid):
        """Per sample: occupancy and rgb (and their complements, exact where they near 1)."""
        for k in range(rounds(chunk, tid)):
            n = tid + k * threads
            occupancy = ti.cast(zero, dt)
            free = ti.cast(1.0, dt)
            rgb = ti.Vector([zero, zero, zero], dt=dt)
            rgb_complement = ti.Vector([zero, zero, zero], dt=dt)
            if mget(mem, blk, plan.valid + n) > 0.0:
                pre = mget(mem, blk, mlps[0].rows[-1].offset + n)
                occupancy = sigmoid(pre)
                free = sigmoid(-pre)
                for a in ti.static(range(3)):
                    pre_c = mget(mem, blk, mlps[1].rows[-1].offset + 3 * n + a)
                    rgb[a] = sigmoid(pre_c)
                    rgb_complement[a] = sigmoid(-pre_c)
            mset(mem, blk, plan.field + 8 * n, occupancy)
            mset(mem, blk, plan.field + 8 * n + 4, free)
            for a in ti.static(range(3)):
                mset(mem, blk, plan.field + 8 * n + 1 + a, rgb[a])
                mset(mem, blk, plan.field + 8 * n + 5 + a, rgb_complement[a])

    @ti.func
    def load_sample(mem: ti.template(), blk, q, s: ti.template()):
        """(o, 1 - o, rgb, t) of sample s of the pass's ray q."""
        field = plan.field + 8 * (q * num_samples + s)
        return (mget(mem, blk, field), mget(mem, blk, field + 4),
                ti.Vector([mget(mem, blk, field + 1 + a) for a in ti.static(range(3))], dt=dt),
                mget(mem, blk, plan.t + q * num_samples + s))

    @ti.func
    def store_gradient(mem: ti.template(), blk, q, s: ti.template(), d_occupancy, d_rgb, o_s, free_s, c_s):
        """dL/d(pre-activation) of sample s's occupancy and rgb, through the output sigmoids, over
        the output rows (o = 0 outside the cube, so these vanish there)."""
        first = q * num_samples
        mset(mem, blk, mlps[0].rows[-1].offset + first + s, d_occupancy * o_s * free_s)
        for a in ti.static(range(3)):
            mset(mem, blk, mlps[1].rows[-1].offset + 3 * (first + s) + a,
                 d_rgb[a] * c_s[a] * mget(mem, blk, plan.field + 8 * (first + s) + 5 + a))

    @ti.func
    def composite_chunk(mem: ti.template(), blk, tid, io: ti.template(), b, c, rays, color_weight,
                        mask_weight, variance_epsilon):
        """Per ray: occupancy compositing, losses, and dL/d(pre-activation) of every sample's
        occupancy and rgb over the output pre-activations."""
        geometry_out = ti.static(mlps[0].rows[-1].offset)
        color_out = ti.static(mlps[1].rows[-1].offset)
        for k in range(rounds(chunk_rays, tid)):
            q = tid + k * threads
            r = c * chunk_rays + q
            first = q * num_samples
            weight_r = ti.cast(zero, dt)
            if r < rays:
                weight_r = io.ray_weight[b, r]
            if weight_r > 0.0:
                scale = weight_r / io.object_weight[b]
                color_r, depth_r, mask_r, variance_r, o, free, cs, ts, transmittance = rays_.composite(
                    mem, load_sample, blk, q)
                loss_depth, loss_color, loss_mask, g_depth, g_color, g_mask = rays_.ray_losses(
                    color_r, depth_r, mask_r, variance_r, (io.target_rgb, io.target_depth, io.target_mask), b, r,
                    scale, color_weight, mask_weight, variance_epsilon)
                # per ray, summed by one thread later: f32 atomics on Taichi shared arrays are unreliable
                mset(mem, blk, plan.ray_terms + 4 * q, scale * loss_depth)
                mset(mem, blk, plan.ray_terms + 4 * q + 1, scale * loss_color)
                mset(mem, blk, plan.ray_terms + 4 * q + 2, scale * loss_mask)
                mset(mem, blk, plan.ray_terms + 4 * q + 3, scale * (loss_depth + color_weight * loss_color
                                                                    + mask_weight * loss_mask))
                rays_.sample_gradients(o, free, cs, ts, transmittance, g_depth, g_color, g_mask, mem, store_gradient,
                                       blk, q)
                rays_.store_ray(io.ray_out, b, r, color_r, depth_r, mask_r, variance_r, loss_depth, loss_color,
                                loss_mask, color_weight, mask_weight)
            else:
                if r < rays:
                    rays_.clear_ray(io.ray_out, b, r)
                for f in ti.static(range(4)):
                    mset(mem, blk, plan.ray_terms + 4 * q + f, 0.0)
                for s in ti.static(range(num_samples)):
                    mset(mem, blk, geometry_out + first + s, 0.0)
                    for a in ti.static(range(3)):
                        mset(mem, blk, color_out + 3 * (first + s) + a, 0.0)

    @ti.func
    def grid_chunk(mem: ti.template(), blk, tid, io: ti.template(), slot):
        """Per valid sample: embedding gradients (left in the embedding rows) into both encodings."""
        for k in range(rounds(chunk, tid)):
            n = tid + k * threads
            if mget(mem, blk, plan.valid + n) > 0.0:
                x = ti.Vector([mget(mem, blk, plan.x + 3 * n + a) for a in ti.static(range(3))], dt=dt)
                for m in ti.static(range(2)):
                    rows = ti.static(mlps[m].rows[0])
                    d_emb = ti.Vector([mget(mem, blk, rows.offset + n * rows.stride + q)
                                       for q in ti.static(range(width))], dt=dt)
                    encodings[m].backward(mem, blk, io.grad_grids[m], slot, x, d_emb)

    @ti.func
    def run_phase(phase: ti.template(), mem: ti.template(), blk, tid, io: ti.template(), b, slot, c, rays,
                  color_weight, mask_weight, variance_epsilon):
        kind, step = ti.static(phase)
        if ti.static(kind == "embed"):
            embed_chunk(mem, blk, tid, io, b, slot, c, rays)
        if ti.static(kind == "forward"):
            for m in ti.static(range(2)):
                if ti.static(step < len(mlps[m].layers)):
                    products.forward(mem, blk, tid, mlps[m], step)
        if ti.static(kind == "field"):
            field_chunk(mem, blk, tid)
        if ti.static(kind == "composite"):
            composite_chunk(mem, blk, tid, io, b, c, rays, color_weight, mask_weight, variance_epsilon)
        if ti.static(kind == "reduce" and step == 0):
            if tid == 0:
                for q in range(chunk_rays):
                    for f in ti.static(range(4)):
                        mset(mem, blk, plan.terms + f,
                             mget(mem, blk, plan.terms + f) + mget(mem, blk, plan.ray_terms + 4 * q + f))
        if ti.static(kind in ("reduce", "backward")):
            for m in ti.static(range(2)):
                layer = ti.static(len(mlps[m].layers) - 1 - step)
                if ti.static(layer >= 0 and kind == "reduce"):
                    products.reduce(mem, blk, tid, mlps[m], layer)
                if ti.static(layer >= 0 and kind == "backward"):
                    products.backward(mem, blk, tid, mlps[m], layer)
        if ti.static(kind == "grid"):
            grid_chunk(mem, blk, tid, io, slot)

    @ti.func
    def train_chunk(mem: ti.template(), blk, tid, io: ti.template(), b, slot, c, rays, color_weight, mask_weight,
                    variance_epsilon):
        """Chunk c of batch entry b, phase after phase. Threads meet at a barrier after each phase
        on CUDA; on the CPU (tid < 0) each phase runs thread after thread."""
        for phase in ti.static(phases):
            if ti.static(shared):
                run_phase(phase, mem, blk, tid, io, b, slot, c, rays, color_weight, mask_weight, variance_epsilon)
                ti.simt.block.sync()
            else:
                for thread in range(threads):
                    run_phase(phase, mem, blk, thread, io, b, slot, c, rays, color_weight, mask_weight,
                              variance_epsilon)

    @ti.func
    def setup_object(mem: ti.template(), blk, tid, io: ti.template(), slot):
        if ti.static(shared):
            block_setup(mem, blk, tid, io, slot)
            ti.simt.block.sync()
        else:
            for thread in range(threads):
                block_setup(mem, blk, thread, io, slot)

    @ti.func
    def flush_object(mem: ti.template(), blk, tid, io: ti.template(), b, slot):
        if ti.static(shared):
            block_flush(mem, blk, tid, io, b, slot)
            ti.simt.block.sync()  # before the block memory is set up again
        else:
            for thread in range(threads):
                block_flush(mem, blk, thread, io, b, slot)

    @ti.func
    def train_range(mem: ti.template(), blk, tid, io: ti.template(), first, last, chunks, rays, color_weight,
                    mask_weight, variance_epsilon):
        """Work items first .. last - 1 of block blk (item w: chunk w % chunks of batch entry
        w // chunks); the object's weights come in and its gradients go out at each change of
        object (the same for every thread of the block, so the barriers inside are uniform)."""
        b = -1
        slot = 0
        for w in range(first, last):
            entry = w // chunks
            if entry != b:
                if b >= 0:
                    flush_object(mem, blk, tid, io, b, slot)
                b = entry
                slot = io.slots[b]
                setup_object(mem, blk, tid, io, slot)
            train_chunk(mem, blk, tid, io, b, slot, w - b * chunks, rays, color_weight, mask_weight, variance_epsilon)
        if b >= 0:
            flush_object(mem, blk, tid, io, b, slot)

    @ti.kernel
    def train_fused(grid_shape: arr2, grid_color: arr2, mlp_geometry: arr2, mlp_color: arr2, world_to_cube: arr3,
                    grad_grid_shape: arr2, grad_grid_color: arr2, grad_mlp_geometry: arr2, grad_mlp_color: arr2,
                    slots: idx1, ray_origin: arr3, ray_dir: arr3, sample_t: arr3, target_rgb: arr3,
                    target_depth: arr2, target_mask: arr2, ray_weight: arr2,
                    terms: arr2, object_weight: arr1, ray_out: arr3, block_memory: arr2,
                    color_weight: dt, mask_weight: dt, variance_epsilon: dt, zero_grads: ti.i32,
                    blocks: ti.i32):
        """Block blk of `blocks` trains the contiguous range blk * T / blocks .. (blk + 1) * T / blocks
        of the T = batch x chunks work items (chunks of chunk_rays rays), so blocks stay balanced
        to one chunk whatever the number of objects."""
        batch = sample_t.shape[0]
        rays = sample_t.shape[1]
        rays_.begin_step(grad_grid_shape, grad_grid_color, grad_mlp_geometry, grad_mlp_color, terms, object_weight,
                         ray_weight, zero_grads)
        io = ti.static(_TrainArrays(
            grids=(grid_shape, grid_color), mlps=(mlp_geometry, mlp_color), world_to_cube=world_to_cube,
            grad_grids=(grad_grid_shape, grad_grid_color), grad_mlps=(grad_mlp_geometry, grad_mlp_color),
            slots=slots, ray_origin=ray_origin, ray_dir=ray_dir, sample_t=sample_t, target_rgb=target_rgb,
            target_depth=target_depth, target_mask=target_mask, ray_weight=ray_weight, terms=terms,
            object_weight=object_weight, ray_out=ray_out))
        chunks = (rays + chunk_rays - 1) // chunk_rays
        total = ti.cast(batch * chunks, ti.i64)  # the products below exceed 32 bits
        if ti.static(shared):
            ti.loop_config(block_dim=threads)
            for blk, tid in ti.ndrange(blocks, threads):
                mem = ti.simt.block.SharedArray((plan.size,), dt)
                train_range(mem, 0, tid, io, ti.cast(blk * total // blocks, ti.i32),
                            ti.cast((blk + 1) * total // blocks, ti.i32), chunks, rays, color_weight, mask_weight,
                            variance_epsilon)
        else:
            for blk in range(blocks):
                train_range(block_memory, blk, -1, io, ti.cast(blk * total // blocks, ti.i32),
                            ti.cast((blk + 1) * total // blocks, ti.i32), chunks, rays, color_weight, mask_weight,
                            variance_epsilon)

    return train_fused
