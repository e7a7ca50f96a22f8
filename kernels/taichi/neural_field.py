"""Taichi kernels of the object models: differentiable training step, render-only, point queries.

`build_kernels(spec, dtype)` compiles (lazily, on first call) one set of kernels closed over the
compile-time sizes of `spec` (grid levels/resolutions, MLP widths, samples per ray, render samples);
object, ray and point counts are runtime shapes, so f32 (production) and f64 (tests) sets, or a
bigger spec, coexist in one process. The numpy float64 specification is
`kernels/reference/training.py`.

Training step (`NeuralFieldKernels.train_step`) = ONE Taichi launch whatever the object count;
its offloaded loops run in order:
  1. zero the per-object loss accumulators (and the gradients, unless accumulating);
  2. per ray: per-object ray-weight sums (the per-object loss normaliser);
  3. per sample: world -> cube, trilinear embeddings, geometry and colour MLP forward; layer
     inputs kept in scratch;
  4. per ray: occupancy compositing, losses, dL/d(occupancy, rgb) of every sample (suffix form,
     no division by 1 - o);
  5. per sample: MLP backward (layer output deltas into scratch) and grid gradients (atomic adds
     to 8 corners x L levels);
  6. per (object, sample tile, MLP parameter): weight/bias gradient = sum over the tile of
     delta x input in a local accumulator, one atomic add per (tile, parameter).
MLP loops over 64-wide layers stay loops (unrolling them costs ~90 s compile and runs slower,
DESIGN §4); only samples-per-ray, 3-wide and 8-corner loops are unrolled.

Per-sample scratch is feature-major by default (consecutive samples of one feature contiguous:
coalesced on CUDA, streaming in the CPU reduction); sample-major is a build option. Scratch
buffers are cached by shape, so steady-state steps allocate nothing.
"""
import dataclasses
import math

import numpy as np
import taichi as ti

from kernels.reference.losses import TERM_NAMES, LossConfig
from kernels.spec import ModelSpec, mlp_layer_offsets
from kernels.taichi import runtime

__all__ = ["build_kernels", "NeuralFieldKernels", "LossConfig", "TERM_NAMES", "render_image",
           "MAX_FLAT_INDEX", "as_ndarray", "param_arrays", "gradient_arrays"]

PARAM_NAMES = ("grid_shape", "grid_color", "mlp_geometry", "mlp_color", "world_to_cube")
GRADIENT_NAMES = ("grad_grid_shape", "grad_grid_color", "grad_mlp_geometry", "grad_mlp_color")


def param_arrays(models) -> tuple:
    """(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube) of an `ObjectModels`
    (kernels/taichi/params.py) or of anything with those attributes."""
    return tuple(getattr(models, name) for name in PARAM_NAMES)


def gradient_arrays(models) -> tuple:
    """(grad_grid_shape, grad_grid_color, grad_mlp_geometry, grad_mlp_color) of an `ObjectModels`."""
    return tuple(getattr(models, name) for name in GRADIENT_NAMES)


def as_ndarray(host: np.ndarray, dtype):
    """A new Taichi ndarray of `dtype` (ti.f32/ti.f64/ti.i32) holding `host`."""
    numpy_type = {ti.f32: np.float32, ti.f64: np.float64, ti.i32: np.int32}[dtype]
    array = ti.ndarray(dtype, np.shape(host))
    array.from_numpy(np.ascontiguousarray(host, dtype=numpy_type))
    return array


MAX_FLAT_INDEX = 2**31 - 1
"""Taichi linearises ndarray indices in int32: every array's element count must stay below this."""

_BUILT: dict = {}


@dataclasses.dataclass(frozen=True)
class _MlpLayout:
    """Compile-time description of one MLP: parameter offsets and scratch columns."""

    layers: tuple  # (weight_offset, bias_offset, fan_in, fan_out) per layer
    input_columns: tuple  # first scratch column (activation array) of each layer's input
    delta_columns: tuple  # first scratch column (delta array) of each layer's output delta
    activation_width: int
    delta_width: int

    @staticmethod
    def of(widths: tuple[int, ...]) -> "_MlpLayout":
        layers = mlp_layer_offsets(widths)
        input_columns, column = [], 0
        for layer in layers:
            input_columns.append(column)
            column += layer[2]
        delta_columns, delta_column = [], 0
        for layer in layers:
            delta_columns.append(delta_column)
            delta_column += layer[3]
        return _MlpLayout(layers, tuple(input_columns), tuple(delta_columns), column, delta_column)


def _check_elements(name: str, shape) -> None:
    if int(np.prod(shape)) > MAX_FLAT_INDEX:
        raise ValueError(f"{name} of shape {tuple(shape)} exceeds Taichi's int32 indexing "
                         f"({MAX_FLAT_INDEX} elements); train fewer objects or rays per launch")


def build_kernels(spec: ModelSpec, dtype=ti.f32, render_samples: int = 24,
                  feature_major: bool | None = None, reduction_tile: int | None = None,
                  interleaved_reduction: bool | None = None, mlp_block: int | None = None) -> "NeuralFieldKernels":
    """Kernels for `spec` in `dtype` (ti.f32 or ti.f64); cached, so equal arguments share compiles.

    render_samples: compile-time samples per ray of `render` (24 for keyframe synthesis).
    feature_major: per-sample scratch layout, default feature-major on both backends: coalesced
        on CUDA, and measured 75 vs 88 ms per step (2 objects x 512 rays, f32, 2 shared cores) on
        CPU, where the MLP weight-gradient reduction streams one feature over a tile's samples.
        Sample-major (False) is kept and tested.
    reduction_tile: samples per MLP-gradient reduction tile (~N / tile atomics per weight and
        object; default 1024 on CUDA, 2048 on CPU).
    interleaved_reduction: tile t holds samples t, t + tiles, ... instead of a contiguous range
        (default on CUDA: coalesced reads across a warp; contiguous on CPU: cache-friendly).
    mlp_block: outputs per pass of a hidden layer in the per-sample forward (inputs per pass in
        its backward): each scratch input is read once per block, with `mlp_block` accumulators in
        registers (default 4; must divide the hidden widths to take effect).
    """
    backend = runtime.current_backend()
    if backend is None:
        raise RuntimeError("call kernels.taichi.runtime.init(backend) before build_kernels")
    if dtype not in (ti.f32, ti.f64):
        raise ValueError(f"dtype must be ti.f32 or ti.f64, got {dtype}")
    if feature_major is None:
        feature_major = True
    if reduction_tile is None:
        reduction_tile = 1024 if backend == "gpu" else 2048
    if interleaved_reduction is None:
        interleaved_reduction = backend == "gpu"
    if mlp_block is None:
        mlp_block = 4
    if int(reduction_tile) < 1 or int(render_samples) < 1 or int(mlp_block) < 1:
        raise ValueError(f"reduction_tile, render_samples and mlp_block must be >= 1, got {reduction_tile}, "
                         f"{render_samples}, {mlp_block}")
    key = (spec, dtype, int(render_samples), bool(feature_major), int(reduction_tile), bool(interleaved_reduction),
           int(mlp_block))
    if key not in _BUILT:
        _BUILT[key] = NeuralFieldKernels(spec, dtype, *key[2:])
    return _BUILT[key]


class NeuralFieldKernels:
    """Compiled kernels of one (spec, dtype). All arrays are Taichi ndarrays of `dtype`
    (indices int32); see each method for shapes."""

    def __init__(self, spec: ModelSpec, dtype, render_samples: int, feature_major: bool, reduction_tile: int,
                 interleaved_reduction: bool, mlp_block: int = 4):
        self.spec, self.dtype, self.render_samples = spec, dtype, render_samples
        self.feature_major, self.reduction_tile = feature_major, reduction_tile
        self.interleaved_reduction = interleaved_reduction
        self.register_block = 4
        """Rows of the weight-gradient reduction's register blocks (4 x 8). Only blocks are
        unrolled, never the 64-wide loops."""
        self.mlp_block = mlp_block
        """Outputs per pass of a hidden layer (inputs per pass of its backward): each input is
        loaded once per block of outputs instead of once per output."""
        self.numpy_dtype = np.float32 if dtype == ti.f32 else np.float64
        self.geometry = _MlpLayout.of(spec.geometry_widths)
        self.color = _MlpLayout.of(spec.color_widths)
        self._scratch: dict = {}
        self.launches = 0
        """Taichi kernel launches issued through this object (counted at the kernel call)."""
        self._compile()

    # ------------------------------------------------------------------ scratch buffers
    def _buffer(self, name: str, shape: tuple, dtype=None):
        key = (name, tuple(int(s) for s in shape))
        if key not in self._scratch:
            _check_elements(name, shape)
            self._scratch[key] = ti.ndarray(dtype or self.dtype, key[1])
        return self._scratch[key]

    def _sample_buffer(self, name: str, batch: int, samples: int, features: int):
        shape = (batch, features, samples) if self.feature_major else (batch, samples, features)
        return self._buffer(name, shape)

    # ------------------------------------------------------------------ input checks
    def _check_array(self, name: str, array, shape: tuple, dtype=None) -> None:
        dtype = dtype or self.dtype
        if tuple(array.shape) != tuple(shape):
            raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(array.shape)}")
        if array.dtype != dtype:
            raise ValueError(f"{name} must be a {dtype} ndarray for this kernel set, got {array.dtype}")

    def _check_params(self, grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube) -> int:
        capacity = grid_shape.shape[0]
        self._check_array("grid_shape", grid_shape, (capacity, self.spec.grid_size))
        self._check_array("grid_color", grid_color, (capacity, self.spec.grid_size))
        self._check_array("mlp_geometry", mlp_geometry, (capacity, self.spec.geometry_mlp_size))
        self._check_array("mlp_color", mlp_color, (capacity, self.spec.color_mlp_size))
        self._check_array("world_to_cube", world_to_cube, (capacity, 3, 4))
        return capacity

    def _check_slots(self, slots, count: int, capacity: int, name: str = "slots") -> None:
        """Shape, dtype and range (one small device->host copy: an out-of-range row would read
        another allocation's memory inside the kernel)."""
        self._check_array(name, slots, (count,), ti.i32)
        host = slots.to_numpy()
        if count and (host.min() < 0 or host.max() >= capacity):
            raise ValueError(f"{name} must index params rows in [0, {capacity}), got values in "
                             f"[{host.min()}, {host.max()}]")

    # ------------------------------------------------------------------ public API
    def zero_gradients(self, *gradients) -> None:
        """Zero any number of 2-D gradient ndarrays (one launch each)."""
        for gradient in gradients:
            self._zero2d(gradient)

    def train_step(self, grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube,
                   grad_grid_shape, grad_grid_color, grad_mlp_geometry, grad_mlp_color,
                   slots, ray_origin, ray_dir, sample_t, target_rgb, target_depth, target_mask, ray_weight,
                   config: LossConfig = LossConfig(), zero_gradients: bool = True):
        """Loss and gradients of one training step, one launch.

        Params [C, ...] (C = model capacity): grid_shape/grid_color [C, G], mlp_geometry [C, Pg],
        mlp_color [C, Pc], world_to_cube [C, 3, 4]; gradients of the same shapes, zeroed first
        (all C rows, inside this launch) unless zero_gradients=False (then accumulated into). slots [B] int32: the params row of
        each batch entry. Rays per batch entry: ray_origin/ray_dir [B, R, 3] (world, t along the
        unnormalised dir), sample_t [B, R, S] increasing, target_rgb [B, R, 3], target_depth
        [B, R] (0 = no depth loss), target_mask [B, R] in {0, 1}, ray_weight [B, R] (0 = padding).
        Returns `terms` [B, 4] ndarray (depth, color, mask, total; see TERM_NAMES), valid until the
        next call with the same B. Per-ray renders of the step: `last_rendered(B, R)`.
        """
        batch, rays, samples = sample_t.shape
        if samples != self.spec.samples_per_ray:
            raise ValueError(f"sample_t has {samples} samples per ray; this kernel set was built for "
                             f"spec.samples_per_ray = {self.spec.samples_per_ray}")
        capacity = self._check_params(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube)
        for name, gradient, value in (("grad_grid_shape", grad_grid_shape, grid_shape),
                                      ("grad_grid_color", grad_grid_color, grid_color),
                                      ("grad_mlp_geometry", grad_mlp_geometry, mlp_geometry),
                                      ("grad_mlp_color", grad_mlp_color, mlp_color)):
            self._check_array(name, gradient, tuple(value.shape))
        self._check_array("ray_origin", ray_origin, (batch, rays, 3))
        self._check_array("ray_dir", ray_dir, (batch, rays, 3))
        self._check_array("target_rgb", target_rgb, (batch, rays, 3))
        for name, array in (("target_depth", target_depth), ("target_mask", target_mask),
                            ("ray_weight", ray_weight)):
            self._check_array(name, array, (batch, rays))
        self._check_slots(slots, batch, capacity)
        n = rays * samples
        terms = self._buffer("terms", (batch, 4))
        object_weight = self._buffer("object_weight", (batch,))
        ray_out = self._buffer("ray_out", (batch, rays, 4 + 3))
        sample_out = self._sample_buffer("sample_out", batch, n, 8)
        sample_grad = self._sample_buffer("sample_grad", batch, n, 4)
        act_g = self._sample_buffer("act_geometry", batch, n, self.geometry.activation_width)
        act_c = self._sample_buffer("act_color", batch, n, self.color.activation_width)
        delta_g = self._sample_buffer("delta_geometry", batch, n, self.geometry.delta_width)
        delta_c = self._sample_buffer("delta_color", batch, n, self.color.delta_width)
        tiles = max(1, math.ceil(n / self.reduction_tile))  # == lanes when interleaved
        self._train(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube,
                    grad_grid_shape, grad_grid_color, grad_mlp_geometry, grad_mlp_color,
                    slots, ray_origin, ray_dir, sample_t, target_rgb, target_depth, target_mask, ray_weight,
                    terms, object_weight, ray_out, sample_out, sample_grad, act_g, act_c, delta_g, delta_c,
                    float(config.color_weight), float(config.mask_weight), float(config.depth_variance_epsilon),
                    1 if zero_gradients else 0, tiles)
        return terms

    def last_rendered(self, batch: int, rays: int) -> dict:
        """numpy rgb [B,R,3], depth, mask, variance and loss (L_depth + lambda_col L_col +
        lambda_mask L_mask, unweighted) [B,R] of the last train_step of that shape; padding rays
        (ray_weight 0) are skipped and read 0."""
        out = self._buffer("ray_out", (batch, rays, 7)).to_numpy()
        return {"rgb": out[..., 0:3], "depth": out[..., 3], "mask": out[..., 4], "variance": out[..., 5],
                "loss": out[..., 6]}

    def render(self, grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube, slots, ray_origin, ray_dir,
               min_transmittance: float = 0.0):
        """(rgb [B,R,3], depth [B,R], mask [B,R]) ndarrays, no gradients, one launch.

        render_samples uniform samples (midpoints of equal sub-intervals) between each ray's
        entry and exit of the unit cube of params row slots[b] (slab test in cube space, entry
        clamped to t >= 0); rays missing the cube render zeros. min_transmittance > 0 stops a
        ray once its transmittance drops below it (0 = exact, the reference's behaviour).
        Buffers are reused by the next call with the same (B, R).
        """
        batch, rays, _ = ray_origin.shape
        capacity = self._check_params(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube)
        self._check_array("ray_origin", ray_origin, (batch, rays, 3))
        self._check_array("ray_dir", ray_dir, (batch, rays, 3))
        self._check_slots(slots, batch, capacity)
        rgb = self._buffer("render_rgb", (batch, rays, 3))
        depth = self._buffer("render_depth", (batch, rays))
        mask = self._buffer("render_mask", (batch, rays))
        act_g = self._sample_buffer("render_act_geometry", batch, rays, self.geometry.activation_width)
        act_c = self._sample_buffer("render_act_color", batch, rays, self.color.activation_width)
        self._render(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube, slots, ray_origin, ray_dir,
                     rgb, depth, mask, act_g, act_c, float(min_transmittance))
        return rgb, depth, mask

    def query(self, grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube, points, object_index,
              points_are_world: bool, with_color: bool = True):
        """(occupancy [P], rgb [P,3]) ndarrays of params row object_index[p] (int32 [P]) at
        points [P,3] (world coordinates if points_are_world, else cube); 0 outside the cube.
        with_color=False skips the colour grid and MLP (rgb stays 0): occupancy lattices for
        marching cubes need only the geometry."""
        count = points.shape[0]
        capacity = self._check_params(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube)
        self._check_array("points", points, (count, 3))
        self._check_slots(object_index, count, capacity, "object_index")
        occupancy = self._buffer("query_occupancy", (count,))
        rgb = self._buffer("query_rgb", (count, 3))
        act_g = self._sample_buffer("query_act_geometry", 1, count, self.geometry.activation_width)
        act_c = self._sample_buffer("query_act_color", 1, count, self.color.activation_width)
        self._query(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube, points, object_index,
                    1 if points_are_world else 0, occupancy, rgb, act_g, act_c, bool(with_color))
        return occupancy, rgb

    def embed(self, grid, points_cube, object_index):
        """[P, L] ndarray: trilinear embedding of grid row object_index[p] at cube points (test hook)."""
        out = self._buffer("embed_out", (points_cube.shape[0], self.spec.grid_levels))
        self._embed(grid, points_cube, object_index, out)
        return out

    # ------------------------------------------------------------------ kernels
    def _compile(self) -> None:  # noqa: C901 - one closure holding every kernel of the set
        dt = self.dtype
        spec = self.spec
        levels = spec.grid_levels
        resolutions = spec.resolutions
        level_offsets = spec.level_offsets
        num_samples = spec.samples_per_ray
        render_samples = self.render_samples
        geometry, color = self.geometry, self.color
        feature_major = self.feature_major
        tile = self.reduction_tile
        block = self.register_block
        mlp_block = self.mlp_block
        interleaved = self.interleaved_reduction
        arr1 = ti.types.ndarray(dtype=dt, ndim=1)
        arr2 = ti.types.ndarray(dtype=dt, ndim=2)
        arr3 = ti.types.ndarray(dtype=dt, ndim=3)
        idx1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
        zero = 0.0

        @ti.func
        def sget(a: ti.template(), k, n, f):
            value = ti.cast(zero, dt)
            if ti.static(feature_major):
                value = a[k, f, n]
            else:
                value = a[k, n, f]
            return value

        @ti.func
        def sset(a: ti.template(), k, n, f, value):
            if ti.static(feature_major):
                a[k, f, n] = value
            else:
                a[k, n, f] = value

        @ti.func
        def to_cube(world_to_cube: ti.template(), slot, p):
            q = ti.Vector([zero, zero, zero], dt=dt)
            for row in ti.static(range(3)):
                q[row] = (world_to_cube[slot, row, 0] * p[0] + world_to_cube[slot, row, 1] * p[1]
                          + world_to_cube[slot, row, 2] * p[2] + world_to_cube[slot, row, 3])
            return q

        @ti.func
        def inside(x):
            return (x[0] >= 0.0 and x[0] <= 1.0 and x[1] >= 0.0 and x[1] <= 1.0
                    and x[2] >= 0.0 and x[2] <= 1.0)

        @ti.func
        def cell(x, level: ti.template()):
            """Lower-corner flat index, fractions and strides of x's cell on `level`."""
            n = ti.static(resolutions[level])
            scaled = x * ti.cast(n - 1, dt)
            lower = ti.Vector([0, 0, 0])
            for axis in ti.static(range(3)):
                lower[axis] = ti.min(ti.max(ti.cast(ti.floor(scaled[axis]), ti.i32), 0), n - 2)
            frac = scaled - ti.cast(lower, dt)
            base = ti.static(level_offsets[level]) + (lower[2] * n + lower[1]) * n + lower[0]
            return base, frac

        @ti.func
        def corner_offset(level: ti.template(), corner: ti.template()):
            n = ti.static(resolutions[level])
            return ti.static((corner & 1) + ((corner >> 1) & 1) * n + ((corner >> 2) & 1) * n * n)

        @ti.func
        def corner_weight(frac, corner: ti.template()):
            weight = ti.cast(1.0, dt)
            for axis in ti.static(range(3)):
                if ti.static((corner >> axis) & 1):
                    weight *= frac[axis]
                else:
                    weight *= 1.0 - frac[axis]
            return weight

        @ti.func
        def embedding(grid: ti.template(), slot, x):
            emb = ti.Vector([zero] * levels, dt=dt)
            for level in ti.static(range(levels)):
                base, frac = cell(x, level)
                acc = ti.cast(zero, dt)
                for corner in ti.static(range(8)):
                    acc += corner_weight(frac, corner) * grid[slot, base + corner_offset(level, corner)]
                emb[level] = acc
            return emb

        @ti.func
        def embedding_backward(grad_grid: ti.template(), slot, x, d_emb):
            for level in ti.static(range(levels)):
                base, frac = cell(x, level)
                for corner in ti.static(range(8)):
                    ti.atomic_add(grad_grid[slot, base + corner_offset(level, corner)],
                                  corner_weight(frac, corner) * d_emb[level])

        @ti.func
        def sigmoid(x):
            return 1.0 / (1.0 + ti.exp(-x))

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
        def mlp_forward(params: ti.template(), slot, act: ti.template(), ks, n, layout: ti.template()):
            """Hidden layers into the activation scratch, returns the sigmoid output vector.

            The input (embedding) must already be in columns [0, L) of `act`."""
            num_layers = ti.static(len(layout.layers))
            for layer in ti.static(range(num_layers - 1)):
                w_off, b_off, fan_in, fan_out = ti.static(layout.layers[layer])
                in_col = ti.static(layout.input_columns[layer])
                out_col = ti.static(layout.input_columns[layer + 1])
                if ti.static(fan_out % mlp_block == 0):
                    # `mlp_block` outputs per pass: each input is loaded once per mlp_block, not per output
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
        def mlp_backward(params: ti.template(), slot, act: ti.template(), delta: ti.template(), ks, n,
                         layout: ti.template(), d_pre_out):
            """Output-layer delta d_pre_out (dL/d pre-activation) -> every layer's delta into the
            delta scratch; returns dL/d input (embedding)."""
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
        def mlp_zero_deltas(delta: ti.template(), ks, n, layout: ti.template()):
            for f in range(layout.delta_width):
                sset(delta, ks, n, f, ti.cast(zero, dt))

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

        @ti.kernel
        def zero2d(a: arr2):
            for i, j in a:
                a[i, j] = 0.0

        @ti.kernel
        def train(grid_shape: arr2, grid_color: arr2, mlp_geometry: arr2, mlp_color: arr2, world_to_cube: arr3,
                  grad_grid_shape: arr2, grad_grid_color: arr2, grad_mlp_geometry: arr2, grad_mlp_color: arr2,
                  slots: idx1, ray_origin: arr3, ray_dir: arr3, sample_t: arr3, target_rgb: arr3,
                  target_depth: arr2, target_mask: arr2, ray_weight: arr2,
                  terms: arr2, object_weight: arr1, ray_out: arr3, sample_out: arr3, sample_grad: arr3,
                  act_g: arr3, act_c: arr3, delta_g: arr3, delta_c: arr3,
                  color_weight: dt, mask_weight: dt, variance_epsilon: dt, zero_grads: ti.i32, tiles: ti.i32):
            batch = sample_t.shape[0]
            rays = sample_t.shape[1]
            n_total = rays * num_samples
            # 1. zero accumulators (and gradients)
            for b in range(batch):
                object_weight[b] = 0.0
                for q in ti.static(range(4)):
                    terms[b, q] = 0.0
            # (the test sits inside the loops: a loop under an `if` would not be parallelised)
            for c, g in grad_grid_shape:
                if zero_grads != 0:
                    grad_grid_shape[c, g] = 0.0
            for c, g in grad_grid_color:
                if zero_grads != 0:
                    grad_grid_color[c, g] = 0.0
            for c, q in grad_mlp_geometry:
                if zero_grads != 0:
                    grad_mlp_geometry[c, q] = 0.0
            for c, q in grad_mlp_color:
                if zero_grads != 0:
                    grad_mlp_color[c, q] = 0.0
            # 2. per-object loss normaliser
            for b, r in ti.ndrange(batch, rays):
                ti.atomic_add(object_weight[b], ray_weight[b, r])
            # 3. per-sample forward
            for b, n in ti.ndrange(batch, n_total):
                r = n // num_samples
                s = n - r * num_samples
                occupancy = ti.cast(zero, dt)
                free = ti.cast(1.0, dt)  # 1 - occupancy, as sigmoid(-pre): exact where o -> 1 in f32
                rgb = ti.Vector([zero, zero, zero], dt=dt)
                rgb_complement = ti.Vector([zero, zero, zero], dt=dt)
                if ray_weight[b, r] > 0.0:
                    slot = slots[b]
                    t = sample_t[b, r, s]
                    p = ti.Vector([ray_origin[b, r, a] + t * ray_dir[b, r, a] for a in ti.static(range(3))])
                    x = to_cube(world_to_cube, slot, p)
                    if inside(x):
                        emb_s = embedding(grid_shape, slot, x)
                        emb_c = embedding(grid_color, slot, x)
                        for q in ti.static(range(levels)):
                            sset(act_g, b, n, q, emb_s[q])
                            sset(act_c, b, n, q, emb_c[q])
                        occupancy_v, free_v = mlp_forward(mlp_geometry, slot, act_g, b, n, geometry)
                        occupancy = occupancy_v[0]
                        free = free_v[0]
                        rgb, rgb_complement = mlp_forward(mlp_color, slot, act_c, b, n, color)
                # columns: o, rgb, 1 - o, 1 - rgb
                sset(sample_out, b, n, 0, occupancy)
                sset(sample_out, b, n, 4, free)
                for a in ti.static(range(3)):
                    sset(sample_out, b, n, 1 + a, rgb[a])
                    sset(sample_out, b, n, 5 + a, rgb_complement[a])
            # 4. per-ray compositing, losses, per-sample output gradients
            for b, r in ti.ndrange(batch, rays):
                weight_r = ray_weight[b, r]
                if weight_r > 0.0:
                    scale = weight_r / object_weight[b]
                    o = ti.Vector([zero] * num_samples, dt=dt)
                    transmittance = ti.Vector([zero] * num_samples, dt=dt)
                    free = ti.Vector([zero] * num_samples, dt=dt)
                    ts = ti.Vector([zero] * num_samples, dt=dt)
                    cs = ti.Matrix([[zero] * 3 for _ in range(num_samples)], dt=dt)
                    color_r = ti.Vector([zero, zero, zero], dt=dt)
                    depth_r = ti.cast(zero, dt)
                    mask_r = ti.cast(zero, dt)
                    through = ti.cast(1.0, dt)
                    for s in ti.static(range(num_samples)):
                        n = r * num_samples + s
                        o[s] = sget(sample_out, b, n, 0)
                        free[s] = sget(sample_out, b, n, 4)
                        for a in ti.static(range(3)):
                            cs[s, a] = sget(sample_out, b, n, 1 + a)
                        ts[s] = sample_t[b, r, s]
                        transmittance[s] = through
                        w = o[s] * through
                        for a in ti.static(range(3)):
                            color_r[a] += w * cs[s, a]
                        depth_r += w * ts[s]
                        mask_r += w
                        through *= free[s]
                    variance_r = ti.cast(zero, dt)
                    for s in ti.static(range(num_samples)):
                        variance_r += o[s] * transmittance[s] * (ts[s] - depth_r) ** 2
                    sigma = ti.sqrt(variance_r + variance_epsilon)
                    m_gt = target_mask[b, r]
                    d_gt = target_depth[b, r]
                    valid_depth = ti.cast(1.0 if d_gt > 0.0 else 0.0, dt)
                    loss_depth = valid_depth * m_gt * ti.abs(d_gt - depth_r) / sigma
                    g_depth = -valid_depth * m_gt * ti.math.sign(d_gt - depth_r) / sigma * scale
                    loss_color = ti.cast(zero, dt)
                    g_color = ti.Vector([zero, zero, zero], dt=dt)
                    for a in ti.static(range(3)):
                        residual = target_rgb[b, r, a] - color_r[a]
                        loss_color += m_gt * ti.abs(residual)
                        g_color[a] = -color_weight * m_gt * ti.math.sign(residual) * scale
                    loss_mask = ti.abs(m_gt - mask_r)
                    g_mask = -mask_weight * ti.math.sign(m_gt - mask_r) * scale
                    ti.atomic_add(terms[b, 0], scale * loss_depth)
                    ti.atomic_add(terms[b, 1], scale * loss_color)
                    ti.atomic_add(terms[b, 2], scale * loss_mask)
                    ti.atomic_add(terms[b, 3], scale * (loss_depth + color_weight * loss_color
                                                        + mask_weight * loss_mask))
                    suffix = ti.cast(zero, dt)
                    for s_rev in ti.static(range(num_samples)):
                        s = ti.static(num_samples - 1 - s_rev)
                        n = r * num_samples + s
                        g = g_depth * ts[s] + g_mask
                        for a in ti.static(range(3)):
                            g += g_color[a] * cs[s, a]
                        sset(sample_grad, b, n, 0, transmittance[s] * (g - suffix))
                        for a in ti.static(range(3)):
                            sset(sample_grad, b, n, 1 + a, o[s] * transmittance[s] * g_color[a])
                        suffix = g * o[s] + free[s] * suffix
                    for a in ti.static(range(3)):
                        ray_out[b, r, a] = color_r[a]
                    ray_out[b, r, 3] = depth_r
                    ray_out[b, r, 4] = mask_r
                    ray_out[b, r, 5] = variance_r
                    ray_out[b, r, 6] = loss_depth + color_weight * loss_color + mask_weight * loss_mask
                else:
                    for q in ti.static(range(7)):
                        ray_out[b, r, q] = 0.0
                    for s in ti.static(range(num_samples)):
                        for q in ti.static(range(4)):
                            sset(sample_grad, b, r * num_samples + s, q, ti.cast(zero, dt))
            # 5. per-sample backward: MLP deltas, grid gradients
            for b, n in ti.ndrange(batch, n_total):
                r = n // num_samples
                s = n - r * num_samples
                slot = slots[b]
                t = sample_t[b, r, s]
                p = ti.Vector([ray_origin[b, r, a] + t * ray_dir[b, r, a] for a in ti.static(range(3))])
                x = to_cube(world_to_cube, slot, p)
                if ray_weight[b, r] > 0.0 and inside(x):
                    d_occ = ti.Vector([sget(sample_grad, b, n, 0) * sget(sample_out, b, n, 0) * sget(sample_out, b, n, 4)])
                    d_emb_s = mlp_backward(mlp_geometry, slot, act_g, delta_g, b, n, geometry, d_occ)
                    d_rgb = ti.Vector([zero, zero, zero], dt=dt)
                    for a in ti.static(range(3)):
                        d_rgb[a] = sget(sample_grad, b, n, 1 + a) * sget(sample_out, b, n, 1 + a) * sget(
                            sample_out, b, n, 5 + a)
                    d_emb_c = mlp_backward(mlp_color, slot, act_c, delta_c, b, n, color, d_rgb)
                    embedding_backward(grad_grid_shape, slot, x, d_emb_s)
                    embedding_backward(grad_grid_color, slot, x, d_emb_c)
                else:
                    mlp_zero_deltas(delta_g, b, n, geometry)
                    mlp_zero_deltas(delta_c, b, n, color)
            # 6. MLP weight gradients per (object, tile, parameter)
            reduce_weight_gradients(grad_mlp_geometry, slots, act_g, delta_g, geometry, batch, n_total, tiles)
            reduce_weight_gradients(grad_mlp_color, slots, act_c, delta_c, color, batch, n_total, tiles)

        @ti.func
        def field_at(grid_shape: ti.template(), grid_color: ti.template(), mlp_geometry: ti.template(),
                     mlp_color: ti.template(), act_g: ti.template(), act_c: ti.template(), slot, ks, n, x,
                     with_color: ti.template()):
            emb_s = embedding(grid_shape, slot, x)
            for q in ti.static(range(levels)):
                sset(act_g, ks, n, q, emb_s[q])
            occupancy_v, free_v = mlp_forward(mlp_geometry, slot, act_g, ks, n, geometry)
            rgb = ti.Vector([zero, zero, zero], dt=dt)
            if ti.static(with_color):
                emb_c = embedding(grid_color, slot, x)
                for q in ti.static(range(levels)):
                    sset(act_c, ks, n, q, emb_c[q])
                rgb, _ = mlp_forward(mlp_color, slot, act_c, ks, n, color)
            return occupancy_v[0], free_v[0], rgb

        @ti.kernel
        def render(grid_shape: arr2, grid_color: arr2, mlp_geometry: arr2, mlp_color: arr2, world_to_cube: arr3,
                   slots: idx1, ray_origin: arr3, ray_dir: arr3, out_rgb: arr3, out_depth: arr2, out_mask: arr2,
                   act_g: arr3, act_c: arr3, min_transmittance: dt):
            for b, r in ti.ndrange(ray_origin.shape[0], ray_origin.shape[1]):
                slot = slots[b]
                origin = to_cube(world_to_cube, slot, ti.Vector([ray_origin[b, r, a] for a in ti.static(range(3))]))
                direction = ti.Vector([zero, zero, zero], dt=dt)
                for row in ti.static(range(3)):
                    direction[row] = (world_to_cube[slot, row, 0] * ray_dir[b, r, 0]
                                      + world_to_cube[slot, row, 1] * ray_dir[b, r, 1]
                                      + world_to_cube[slot, row, 2] * ray_dir[b, r, 2])
                t_near = ti.cast(zero, dt)
                t_far = ti.cast(ti.math.inf, dt)
                for a in ti.static(range(3)):
                    if direction[a] != 0.0:
                        t0 = (0.0 - origin[a]) / direction[a]
                        t1 = (1.0 - origin[a]) / direction[a]
                        t_near = ti.max(t_near, ti.min(t0, t1))
                        t_far = ti.min(t_far, ti.max(t0, t1))
                    elif origin[a] < 0.0 or origin[a] > 1.0:
                        t_far = -1.0
                color_r = ti.Vector([zero, zero, zero], dt=dt)
                depth_r = ti.cast(zero, dt)
                mask_r = ti.cast(zero, dt)
                if t_far > t_near:
                    through = ti.cast(1.0, dt)
                    step = (t_far - t_near) / render_samples
                    for s in range(render_samples):
                        t = t_near + (s + 0.5) * step
                        x = origin + t * direction
                        if inside(x):
                            occupancy, free, rgb = field_at(grid_shape, grid_color, mlp_geometry, mlp_color,
                                                            act_g, act_c, slot, b, r, x, True)
                            w = occupancy * through
                            color_r += w * rgb
                            depth_r += w * t
                            mask_r += w
                            through *= free
                            if through < min_transmittance:
                                break
                for a in ti.static(range(3)):
                    out_rgb[b, r, a] = color_r[a]
                out_depth[b, r] = depth_r
                out_mask[b, r] = mask_r

        @ti.kernel
        def query(grid_shape: arr2, grid_color: arr2, mlp_geometry: arr2, mlp_color: arr2, world_to_cube: arr3,
                  points: arr2, object_index: idx1, points_are_world: ti.i32, out_occupancy: arr1, out_rgb: arr2,
                  act_g: arr3, act_c: arr3, with_color: ti.template()):
            for p in range(points.shape[0]):
                slot = object_index[p]
                x = ti.Vector([points[p, a] for a in ti.static(range(3))])
                if points_are_world != 0:
                    x = to_cube(world_to_cube, slot, x)
                occupancy = ti.cast(zero, dt)
                rgb = ti.Vector([zero, zero, zero], dt=dt)
                if inside(x):
                    occupancy, _, rgb = field_at(grid_shape, grid_color, mlp_geometry, mlp_color, act_g, act_c,
                                                 slot, 0, p, x, with_color)
                out_occupancy[p] = occupancy
                for a in ti.static(range(3)):
                    out_rgb[p, a] = rgb[a]

        @ti.kernel
        def embed(grid: arr2, points: arr2, object_index: idx1, out: arr2):
            for p in range(points.shape[0]):
                x = ti.Vector([points[p, a] for a in ti.static(range(3))])
                emb = embedding(grid, object_index[p], x)
                for q in ti.static(range(levels)):
                    out[p, q] = emb[q]

        self._zero2d, self._train, self._render, self._query, self._embed = (
            self._counted(kernel) for kernel in (zero2d, train, render, query, embed))

    def _counted(self, kernel):
        """The Taichi kernel, counting its launches in self.launches."""
        def launch(*args):
            self.launches += 1
            return kernel(*args)
        return launch


def render_image(kernels: NeuralFieldKernels, grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube,
                 object_slot: int, T_wc: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                 width: int, height: int, min_transmittance: float = 0.0):
    """numpy (rgb [H,W,3], depth [H,W] planar metres, mask [H,W]) of one object seen by camera T_wc.

    Pixel (u, v) casts dir = R_wc ((u - cx)/fx, (v - cy)/fy, 1) from the camera centre, so the
    rendered depth is planar z (DESIGN §2)."""
    T_wc = np.asarray(T_wc, dtype=np.float64)
    if T_wc.shape != (4, 4):
        raise ValueError(f"T_wc must be a 4x4 camera-to-world matrix, got shape {T_wc.shape}")
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    camera_dirs = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
    dirs = camera_dirs @ T_wc[:3, :3].T
    origins = np.broadcast_to(T_wc[:3, 3], dirs.shape)
    nd = kernels.numpy_dtype
    origin_nd = ti.ndarray(kernels.dtype, (1, dirs.shape[0], 3))
    origin_nd.from_numpy(np.ascontiguousarray(origins[None], dtype=nd))
    dir_nd = ti.ndarray(kernels.dtype, (1, dirs.shape[0], 3))
    dir_nd.from_numpy(np.ascontiguousarray(dirs[None], dtype=nd))
    slots = ti.ndarray(ti.i32, (1,))
    slots.from_numpy(np.array([object_slot], dtype=np.int32))
    rgb, depth, mask = kernels.render(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube, slots,
                                      origin_nd, dir_nd, min_transmittance)
    return (rgb.to_numpy()[0].reshape(height, width, 3), depth.to_numpy()[0].reshape(height, width),
            mask.to_numpy()[0].reshape(height, width))
