"""`NeuralFieldKernels`: the API of one kernel set (training step, render, point queries, embed):
input checks, cached work arrays, launch counting. The kernels themselves live in the pass and
render modules; `build.build_kernels` makes and caches these objects."""
import numpy as np
import taichi as ti

from kernels.host.losses import LossConfig
from kernels.spec import ModelSpec
from kernels.taichi import runtime
from kernels.taichi.field.compositing import RAY_OUTPUTS
from kernels.taichi.field.fused import FusedOptions, block_plan, fused_pass
from kernels.taichi.field.mlp import MlpLayout
from kernels.taichi.field.render import embed_kernel, query_kernel, render_kernel, zero_kernel
from kernels.taichi.field.scratch import Buffers
from kernels.taichi.field.staged import REGISTER_BLOCK, StagedOptions, staged_pass

QUERY_CHUNK = 1 << 21
"""Points per query launch for the default object model (~130 scratch floats per point)."""
QUERY_SCRATCH_FLOATS = QUERY_CHUNK * 130
"""Scratch floats one query launch of `query_points` may use: wider models (the 128-wide MLP
background, ~850 floats per point) query fewer points per launch."""
MIN_QUERY_BUCKET = 1 << 10
"""Fewest points a query launch is padded to (`query_points`)."""


class NeuralFieldKernels:
    """Compiled kernels of one (spec, dtype, options). All arrays are Taichi ndarrays of `dtype`
    (indices int32); see each method for shapes."""

    def __init__(self, spec: ModelSpec, dtype, options, shared_memory: bool):
        self.spec, self.dtype, self.options = spec, dtype, options
        self.render_samples = options.render_samples
        self.feature_major = options.feature_major
        self.reduction_tile = options.reduction_tile
        self.interleaved_reduction = options.interleaved_reduction
        self.register_block = REGISTER_BLOCK
        self.mlp_block = options.mlp_block
        self.fused_training = options.fused_training
        self.shared_memory = shared_memory
        """Block memory of the fused pass in CUDA shared memory (else a scratch row per block, the
        same algorithm run thread by thread on the CPU)."""
        self.fallback_reason: str | None = None
        """Why the default training pass is the staged one where the fused one would have been
        chosen (build_kernels sets it; e.g. a block plan larger than the card's shared memory)."""
        self.numpy_dtype = np.float32 if dtype == ti.f32 else np.float64
        self.geometry = MlpLayout.of(spec.geometry_widths)
        self.color = MlpLayout.of(spec.color_widths)
        if options.fused_training:
            self.training = fused_pass(spec, dtype, FusedOptions(options.block_threads, options.block_rays),
                                       shared_memory)
            self.plan = self.training.plan
        else:
            self.training = staged_pass(spec, dtype, StagedOptions(options.feature_major, options.reduction_tile,
                                                                   options.interleaved_reduction, options.mlp_block))
            self.plan = block_plan(spec, dtype, options.block_threads, options.block_rays)
        """The training pass (`fused.FusedPass` or `staged.StagedPass`), shared by every kernel
        set of the same spec, dtype and pass options."""
        self.chunk_samples = self.plan.samples
        """Samples one block of the fused pass trains at a time (their MLP weight gradients meet in
        block memory)."""
        self.render_kernel = render_kernel(spec, dtype, options.render_samples, options.feature_major,
                                           options.mlp_block)
        self.query_kernel = query_kernel(spec, dtype, options.feature_major, options.mlp_block)
        self.embed_kernel = embed_kernel(spec, dtype)
        self.zero_kernel = zero_kernel(dtype)
        self.buffers = Buffers(dtype, options.feature_major)
        self.launches = 0
        """Taichi kernel launches issued through this object."""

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
        """Shape, dtype and range: an out-of-range row would read another allocation's memory
        inside the kernel. Arrays filled by `runtime.upload(..., remember=True)` are checked on
        their host copy; others cost a device->host copy (which waits for the device)."""
        self._check_array(name, slots, (count,), ti.i32)
        host = runtime.uploaded(slots)
        if host is None:
            host = slots.to_numpy()
        if count and (host.min() < 0 or host.max() >= capacity):
            raise ValueError(f"{name} must index params rows in [0, {capacity}), got values in "
                             f"[{host.min()}, {host.max()}]")

    # ------------------------------------------------------------------ public API
    def zero_gradients(self, *gradients) -> None:
        """Zero any number of 2-D gradient ndarrays (one launch each)."""
        for gradient in gradients:
            self.launches += 1
            self.zero_kernel(gradient)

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
        terms = self.buffers.get("terms", (batch, 4))
        object_weight = self.buffers.get("object_weight", (batch,))
        ray_out = self.buffers.get("ray_out", (batch, rays, RAY_OUTPUTS))
        scalars = (float(config.color_weight), float(config.mask_weight), float(config.depth_variance_epsilon),
                   1 if zero_gradients else 0)
        arrays = (grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube,
                  grad_grid_shape, grad_grid_color, grad_mlp_geometry, grad_mlp_color,
                  slots, ray_origin, ray_dir, sample_t, target_rgb, target_depth, target_mask, ray_weight,
                  terms, object_weight, ray_out)
        self.launches += 1
        self.training.launch(self.buffers, arrays, scalars, batch, rays)
        return terms

    def last_rendered(self, batch: int, rays: int) -> dict:
        """numpy rgb [B,R,3], depth, mask, variance and loss (L_depth + lambda_col L_col +
        lambda_mask L_mask, unweighted) [B,R] of the last train_step of that shape; padding rays
        (ray_weight 0) are skipped and read 0."""
        out = self.buffers.get("ray_out", (batch, rays, RAY_OUTPUTS)).to_numpy()
        return {"rgb": out[..., 0:3], "depth": out[..., 3], "mask": out[..., 4], "variance": out[..., 5],
                "loss": out[..., 6]}

    def render(self, grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube, slots, ray_origin, ray_dir,
               min_transmittance: float = 0.0, box_cube=None):
        """(rgb [B,R,3], depth [B,R], mask [B,R]) ndarrays, no gradients, one launch.

        render_samples uniform samples (midpoints of equal sub-intervals) between each ray's
        entry and exit of the box box_cube[b] = (lower xyz, upper xyz) in the cube coordinates of
        params row slots[b] (slab test in cube space, entry clamped to t >= 0; default the whole
        unit cube); rays missing the box render zeros. The cube of a flat object (a table) is
        mostly empty space its training never looked at: rendering only its box keeps what the
        model invents there out of library clouds and synthetic keyframes. min_transmittance > 0
        stops a ray once its transmittance drops below it (0 = exact, the reference's behaviour).
        Buffers are reused by the next call with the same (B, R).
        """
        batch, rays, _ = ray_origin.shape
        capacity = self._check_params(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube)
        self._check_array("ray_origin", ray_origin, (batch, rays, 3))
        self._check_array("ray_dir", ray_dir, (batch, rays, 3))
        self._check_slots(slots, batch, capacity)
        if box_cube is None:
            fresh = not self.buffers.has("render_unit_box", (batch, 6))
            box_cube = self.buffers.get("render_unit_box", (batch, 6))
            if fresh:
                box_cube.from_numpy(np.tile(np.array([0, 0, 0, 1, 1, 1], self.numpy_dtype), (batch, 1)))
        self._check_array("box_cube", box_cube, (batch, 6))
        rgb = self.buffers.get("render_rgb", (batch, rays, 3))
        depth = self.buffers.get("render_depth", (batch, rays))
        mask = self.buffers.get("render_mask", (batch, rays))
        act_g = self.buffers.samples("render_act_geometry", batch, rays, self.geometry.activation_width)
        act_c = self.buffers.samples("render_act_color", batch, rays, self.color.activation_width)
        self.launches += 1
        self.render_kernel(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube, slots, ray_origin, ray_dir,
                           box_cube, rgb, depth, mask, act_g, act_c, float(min_transmittance))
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
        occupancy = self.buffers.get("query_occupancy", (count,))
        rgb = self.buffers.get("query_rgb", (count, 3))
        act_g = self.buffers.samples("query_act_geometry", 1, count, self.geometry.activation_width)
        act_c = self.buffers.samples("query_act_color", 1, count, self.color.activation_width)
        self.launches += 1
        self.query_kernel(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube, points, object_index,
                          1 if points_are_world else 0, occupancy, rgb, act_g, act_c, bool(with_color))
        return occupancy, rgb

    def query_points(self, models, points: np.ndarray, slot: int, points_are_world: bool,
                     with_color: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """numpy float64 (occupancy [P], rgb [P, 3]) of slot `slot` of `models` (an `ObjectModels`
        of this spec and dtype) at host points [P, 3], in launches of at most QUERY_CHUNK points
        (fewer for wide MLPs, whose per-point scratch is larger)."""
        points = np.asarray(points)
        occupancy = np.empty(len(points), np.float64)
        rgb = np.empty((len(points), 3), np.float64)
        scratch_per_point = self.geometry.activation_width + self.color.activation_width
        chunk_points = max(1, min(QUERY_CHUNK, QUERY_SCRATCH_FLOATS // scratch_per_point))
        for start in range(0, len(points), chunk_points):
            count = min(chunk_points, len(points) - start)
            # The work arrays are cached by shape (Buffers): every distinct chunk length would keep
            # its own set, up to a GB of scratch each, for the process's life. Lengths padded to a
            # power of two (at least MIN_QUERY_BUCKET) bound them to a few sizes.
            padded = min(chunk_points, max(MIN_QUERY_BUCKET, 1 << max(count - 1, 0).bit_length()))
            chunk = np.zeros((padded, 3), self.numpy_dtype)
            chunk[:count] = points[start:start + count]
            index = ti.ndarray(ti.i32, (padded,))
            index.fill(slot)
            points_device = ti.ndarray(self.dtype, chunk.shape)
            points_device.from_numpy(chunk)
            occ, col = self.query(models.grid_shape, models.grid_color, models.mlp_geometry, models.mlp_color,
                                  models.world_to_cube, points_device, index, points_are_world, with_color)
            occupancy[start:start + count] = occ.to_numpy()[:count]
            rgb[start:start + count] = col.to_numpy()[:count]
        return occupancy, rgb

    def embed(self, grid, points_cube, object_index):
        """[P, W] ndarray: embedding (trilinear grid, or frequency encoding in the row's frame) of
        grid row object_index[p] at cube points (test hook)."""
        out = self.buffers.get("embed_out", (points_cube.shape[0], self.spec.embedding_width))
        self.launches += 1
        self.embed_kernel(grid, points_cube, object_index, out)
        return out
