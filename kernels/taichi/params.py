"""Batched parameters, gradients and AdamW state of all object models, as Taichi ndarrays.

Every array has a leading object axis of length `capacity`; a slot is one object. Sizes come from
`kernels.spec.ModelSpec`. Shapes are runtime values for Taichi, so growing the capacity or
loading a checkpoint of another capacity reallocates arrays without recompiling any kernel.

Arrays (dtype = the container's float type unless noted):

* `grid_shape`, `grid_color`            [cap, G]      dense multi-resolution grids
* `mlp_geometry`, `mlp_color`           [cap, Pg|Pc]  flat MLP vectors (W row-major, then b)
* `world_to_cube`                       [cap, 3, 4]   x_cube = A x_world + b, stored as [A | b]
* `grad_<group>`                        same as group gradients, accumulated by the backward kernels
* `adam_m_<group>`, `adam_v_<group>`    same as group AdamW first and second moments
* `steps`                               [cap] int32   AdamW updates taken by each object
* `frozen`                              [cap, 2] int32  column FROZEN_GRIDS (both grids) and
                                                      FROZEN_MLPS (both MLPs); 1 = not updated
"""

import numpy as np
import taichi as ti

from kernels.host.init import PARAMETER_GROUPS, initial_parameters
from kernels.spec import ModelSpec
from kernels.taichi import runtime

PARAM_NAMES = ("grid_shape", "grid_color", "mlp_geometry", "mlp_color", "world_to_cube")
"""The arrays a neural-field kernel reads, in its argument order."""
GRADIENT_NAMES = ("grad_grid_shape", "grad_grid_color", "grad_mlp_geometry", "grad_mlp_color")
"""The gradient arrays a training step writes, in its argument order."""

FROZEN_GRIDS = 0
"""Column of `frozen` for the shape and colour grids."""
FROZEN_MLPS = 1
"""Column of `frozen` for the geometry and colour MLPs."""

def numpy_dtype(dtype) -> type:
    """numpy twin of a Taichi float type (f32 or f64)."""
    if dtype not in (ti.f32, ti.f64):
        raise ValueError(f"object models support ti.f32 or ti.f64, got {dtype!r}")
    return runtime.numpy_dtype(dtype)


def param_arrays(models) -> tuple:
    """(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube) of an `ObjectModels` or of
    anything with those attributes."""
    return tuple(getattr(models, name) for name in PARAM_NAMES)


def gradient_arrays(models) -> tuple:
    """(grad_grid_shape, grad_grid_color, grad_mlp_geometry, grad_mlp_color) of an `ObjectModels`."""
    return tuple(getattr(models, name) for name in GRADIENT_NAMES)


def _moment_names(group: str) -> tuple[str, str]:
    return f"adam_m_{group}", f"adam_v_{group}"


@ti.kernel
def _gather_rows(src: ti.types.ndarray(ndim=2), slots: ti.types.ndarray(dtype=ti.i32, ndim=1),
                 dst: ti.types.ndarray(ndim=2)):
    for s, i in ti.ndrange(dst.shape[0], dst.shape[1]):
        dst[s, i] = src[slots[s], i]


@ti.kernel
def _scatter_rows(src: ti.types.ndarray(ndim=2), slots: ti.types.ndarray(dtype=ti.i32, ndim=1),
                  dst: ti.types.ndarray(ndim=2)):
    for s, i in ti.ndrange(src.shape[0], src.shape[1]):
        dst[slots[s], i] = src[s, i]


@ti.kernel
def _copy_prefix(src: ti.types.ndarray(), dst: ti.types.ndarray()):
    # dst has at least as many rows as src and the same trailing shape (grow()).
    for I in ti.grouped(src):
        dst[I] = src[I]


@ti.kernel
def _zero_four(a: ti.types.ndarray(ndim=2), b: ti.types.ndarray(ndim=2),
               c: ti.types.ndarray(ndim=2), d: ti.types.ndarray(ndim=2)):
    for k, i in ti.ndrange(a.shape[0], a.shape[1]):
        a[k, i] = 0
    for k, i in ti.ndrange(b.shape[0], b.shape[1]):
        b[k, i] = 0
    for k, i in ti.ndrange(c.shape[0], c.shape[1]):
        c[k, i] = 0
    for k, i in ti.ndrange(d.shape[0], d.shape[1]):
        d[k, i] = 0


class ObjectModels:
    """Parameters, gradients and optimiser state of up to `capacity` object models.

    `dtype` is ti.f32 in production and ti.f64 in tests (or their names 'f32', 'f64'); containers of
    both types can coexist.
    Slots are plain indices; which slots are in use is the engine's business.
    """

    def __init__(self, spec: ModelSpec, dtype=ti.f32, capacity: int = 8):
        dtype = runtime.dtype(dtype) if isinstance(dtype, str) else dtype
        self.spec = spec
        self.dtype = dtype
        self.np_dtype = numpy_dtype(dtype)
        if int(capacity) < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if spec.encoding == "grid" and min(spec.resolutions) < 2:
            raise ValueError(f"every grid level needs >= 2 vertices per side, got resolutions {spec.resolutions}")
        self.group_sizes = {"grid_shape": spec.grid_size, "grid_color": spec.grid_size,
                            "mlp_geometry": spec.geometry_mlp_size, "mlp_color": spec.color_mlp_size}
        self._scratch: dict = {}
        self._allocate(int(capacity))

    # ------------------------------------------------------------------ layout
    def _array_specs(self, capacity: int) -> dict[str, tuple]:
        """name -> (Taichi dtype, shape) of every array held, in a fixed order."""
        specs = {}
        for group, size in self.group_sizes.items():
            specs[group] = (self.dtype, (capacity, size))
        specs["world_to_cube"] = (self.dtype, (capacity, 3, 4))
        for group, size in self.group_sizes.items():
            m_name, v_name = _moment_names(group)
            specs[m_name] = (self.dtype, (capacity, size))
            specs[v_name] = (self.dtype, (capacity, size))
        specs["steps"] = (ti.i32, (capacity,))
        specs["frozen"] = (ti.i32, (capacity, 2))
        for group, size in self.group_sizes.items():
            specs[f"grad_{group}"] = (self.dtype, (capacity, size))
        return specs

    @property
    def state_names(self) -> tuple[str, ...]:
        """Arrays saved by state_dict(): everything except gradients (they are per-step scratch)."""
        return tuple(name for name in self._array_specs(1) if not name.startswith("grad_"))

    def _allocate(self, capacity: int) -> None:
        self.capacity = capacity
        for name, (dtype, shape) in self._array_specs(capacity).items():
            array = ti.ndarray(dtype, shape)
            array.fill(0)
            setattr(self, name, array)
        self._scratch.clear()

    def array(self, name: str, ndim: int | None = None):
        """The ndarray called `name` (a group, `grad_<group>`, `adam_m_<group>`, `steps`, ...)."""
        specs = self._array_specs(1)
        if name not in specs or (ndim is not None and len(specs[name][1]) != ndim):
            known = sorted(n for n, (_, shape) in specs.items() if ndim is None or len(shape) == ndim)
            raise KeyError(f"ObjectModels has no {'' if ndim is None else f'{ndim}-D '}array {name!r}; known: {known}")
        return getattr(self, name)

    def scratch(self, name: str, dtype, shape: tuple[int, ...]):
        """A cached work ndarray for kernels (e.g. AdamW's per-object bias corrections).

        Reallocated only when the requested shape or dtype changes; contents are undefined.
        """
        key = (name, dtype, tuple(shape))
        array = self._scratch.get(name)
        if array is None or array[0] != key:
            array = (key, ti.ndarray(dtype, tuple(shape)))
            self._scratch[name] = array
        return array[1]

    def scratch_rows(self, name: str, dtype, rows: int, trailing: tuple[int, ...]):
        """A cached work ndarray of shape [R, *trailing] with R >= rows (a power of two).

        Kept while it is large enough, so a batch whose size varies from call to call does not
        reallocate; contents are undefined and kernels must ignore rows past the ones they use.
        """
        key = (name, dtype, tuple(trailing))
        array = self._scratch.get(name)
        if array is None or array[0][:3] != key or array[1].shape[0] < rows:
            capacity = 1 << max(0, int(rows) - 1).bit_length()
            array = (key, ti.ndarray(dtype, (capacity, *trailing)))
            self._scratch[name] = array
        return array[1]

    def upload_cached(self, name: str, host: np.ndarray, dtype=None):
        """A device copy of a small host array, uploaded again only when its contents change
        (`runtime.upload`: no wait for the device; the host copy stays known to
        `runtime.uploaded`, so a slot-range check needs no read-back). dtype: a Taichi type or its
        name ('i32', 'f32', ...); default the twin of host's numpy dtype.
        """
        host = np.ascontiguousarray(host)
        dtype = runtime.twin_of(host.dtype) if dtype is None else runtime.dtype(dtype)
        key = ("upload", name, dtype, host.shape)
        entry = self._scratch.get(f"upload:{name}")
        if entry is None or entry[0] != key:
            entry = (key, ti.ndarray(dtype, host.shape), None)
        if entry[2] is None or not np.array_equal(entry[2], host):
            runtime.upload(entry[1], host, remember=True)
            entry = (key, entry[1], host.copy())
        self._scratch[f"upload:{name}"] = entry
        return entry[1]

    # ------------------------------------------------------------------ capacity
    def grow(self, min_capacity: int) -> None:
        """Ensure capacity >= min_capacity (at least doubling), keeping every array's contents.

        New slots are zero (parameters, moments, steps, frozen flags and transforms).
        """
        min_capacity = int(min_capacity)
        if min_capacity <= self.capacity:
            return
        new_capacity = max(min_capacity, 2 * self.capacity)
        old = {name: getattr(self, name) for name in self._array_specs(1)}
        self._allocate(new_capacity)
        for name, src in old.items():
            _copy_prefix(src, getattr(self, name))

    # ------------------------------------------------------------------ slot access helpers
    def check_slots(self, slots, what: str) -> np.ndarray:
        """`slots` as distinct int32 indices in [0, capacity), or an error naming `what`."""
        slots = np.atleast_1d(np.asarray(slots))
        if slots.size == 0:
            slots = slots.astype(np.int32)
        if slots.ndim != 1 or not np.issubdtype(slots.dtype, np.integer):
            raise ValueError(f"{what}: slots must be a 1-D sequence of integers, got {slots!r}")
        slots = slots.astype(np.int32)
        if slots.size and (slots.min() < 0 or slots.max() >= self.capacity):
            raise IndexError(f"{what}: slots {slots.tolist()} outside [0, {self.capacity})")
        if len(np.unique(slots)) != len(slots):
            raise ValueError(f"{what}: slots must be distinct, got {slots.tolist()}")
        return slots

    def _slots_ndarray(self, slots: np.ndarray):
        array = ti.ndarray(ti.i32, (len(slots),))
        runtime.upload(array, slots)
        return array

    def read_rows(self, name: str, slots) -> np.ndarray:
        """[S, n] numpy copy of rows `slots` of a 2-D array, gathered on the device."""
        slots = self.check_slots(slots, f"read_rows({name!r})")
        src = self.array(name, ndim=2)
        dst = ti.ndarray(src.dtype, (len(slots), src.shape[1]))
        _gather_rows(src, self._slots_ndarray(slots), dst)
        return dst.to_numpy()

    def write_rows(self, name: str, slots, values: np.ndarray) -> None:
        """Write [S, n] `values` into rows `slots` of a 2-D array (cast to the array's dtype)."""
        slots = self.check_slots(slots, f"write_rows({name!r})")
        dst = self.array(name, ndim=2)
        values = np.asarray(values)
        expected = (len(slots), dst.shape[1])
        if values.shape != expected:
            raise ValueError(f"write_rows({name!r}): values must have shape {expected}, got {values.shape}")
        if not np.all(np.isfinite(values)):
            raise ValueError(f"write_rows({name!r}): values contain NaN or inf")
        src = ti.ndarray(dst.dtype, expected)
        runtime.upload(src, values)
        _scatter_rows(src, self._slots_ndarray(slots), dst)

    def _host_dtype(self, name: str):
        return np.int32 if self._array_specs(1)[name][0] == ti.i32 else self.np_dtype

    def _write_small(self, name: str, slots: np.ndarray, values: np.ndarray) -> None:
        # steps / frozen / world_to_cube are tiny: a host read-modify-write is simplest.
        array = self.array(name)
        host = array.to_numpy()
        host[slots] = values
        array.from_numpy(host)

    # ------------------------------------------------------------------ initialisation
    def initialise(self, slots, seed: int) -> None:
        """Fresh seeded models in `slots` (see `kernels.host.init` for the distributions).

        Each slot's values depend only on (seed, slot). Moments, gradients and step counters of
        those slots are zeroed, and so are their frozen flags, except that a frequency-encoded
        model's grid groups (its fixed encoding frame, kernels/spec.py) start frozen; transforms are
        left as they are (use set_transform).
        """
        slots = self.check_slots(slots, "initialise")
        if len(slots) == 0:
            return
        values = [initial_parameters(self.spec, seed, int(slot)) for slot in slots]
        for group in PARAMETER_GROUPS:
            self.write_rows(group, slots, np.stack([v[group] for v in values]))
            zeros = np.zeros((len(slots), self.group_sizes[group]))
            for name in (*_moment_names(group), f"grad_{group}"):
                self.write_rows(name, slots, zeros)
        self._write_small("steps", slots, 0)
        frozen = np.zeros((len(slots), 2), np.int32)
        if self.spec.encoding == "frequency":
            frozen[:, FROZEN_GRIDS] = 1  # weight decay would otherwise shrink the frame
        self._write_small("frozen", slots, frozen)

    def zero_grad(self) -> None:
        """Zero the four gradient arrays of every slot in one launch."""
        _zero_four(self.grad_grid_shape, self.grad_grid_color, self.grad_mlp_geometry, self.grad_mlp_color)

    # ------------------------------------------------------------------ transforms and flags
    def set_transforms(self, slots, world_to_cube: np.ndarray) -> None:
        """Set [S, 3, 4] world->cube maps [A | b] of `slots`; A must be invertible."""
        slots = self.check_slots(slots, "set_transforms")
        world_to_cube = validate_transforms(world_to_cube, len(slots), "world_to_cube")
        self._write_small("world_to_cube", slots, world_to_cube)

    def set_transform(self, slot: int, world_to_cube: np.ndarray) -> None:
        """Set the 3x4 world->cube map [A | b] of one slot (x_cube = A x_world + b)."""
        self.set_transforms([slot], np.asarray(world_to_cube)[None])

    def transforms(self, slots) -> np.ndarray:
        """[S, 3, 4] float64 world->cube maps of `slots`."""
        slots = self.check_slots(slots, "transforms")
        return self.world_to_cube.to_numpy()[slots].astype(np.float64)

    def set_frozen(self, slot: int, grids: bool, mlps: bool) -> None:
        """Freeze (True) or unfreeze the grids and MLPs of one slot for AdamW."""
        slots = self.check_slots([slot], "set_frozen")
        self._write_small("frozen", slots, np.array([[int(bool(grids)), int(bool(mlps))]], np.int32))

    # ------------------------------------------------------------------ whole objects
    def get_object(self, slot: int) -> dict[str, np.ndarray]:
        """numpy copy of one slot: groups, moments ([n] each), world_to_cube [3,4], step [], frozen [2]."""
        slots = self.check_slots([slot], "get_object")
        out = {}
        for name in self.state_names:
            if name in ("steps", "frozen", "world_to_cube"):
                continue
            out[name] = self.read_rows(name, slots)[0]
        out["world_to_cube"] = self.world_to_cube.to_numpy()[slots[0]]
        out["step"] = np.array(self.steps.to_numpy()[slots[0]], dtype=np.int32)
        out["frozen"] = self.frozen.to_numpy()[slots[0]]
        return out

    def set_object(self, slot: int, values: dict[str, np.ndarray]) -> None:
        """Write one slot from a get_object()-style dict.

        Required: the four parameter groups. Optional: `world_to_cube` (kept if absent), the
        `adam_m_*`/`adam_v_*` moments and `step` (zero if absent: a fresh optimiser state), and
        `frozen` (zero if absent). Gradients of the slot are zeroed. Unknown keys are an error.
        """
        slots = self.check_slots([slot], "set_object")
        moment_keys = [name for group in PARAMETER_GROUPS for name in _moment_names(group)]
        known = set(PARAMETER_GROUPS) | set(moment_keys) | {"world_to_cube", "step", "frozen"}
        unknown = sorted(set(values) - known)
        if unknown:
            raise KeyError(f"set_object: unknown keys {unknown}; known: {sorted(known)}")
        missing = [group for group in PARAMETER_GROUPS if group not in values]
        if missing:
            raise KeyError(f"set_object: missing parameter groups {missing}")
        for name in (*PARAMETER_GROUPS, *moment_keys):
            size = self.group_sizes[name.split("_", 2)[-1] if name.startswith("adam_") else name]
            row = np.asarray(values[name]) if name in values else np.zeros(size)
            if row.shape != (size,):
                raise ValueError(f"set_object: {name!r} must have shape ({size},), got {row.shape}")
            self.write_rows(name, slots, row[None])
        for group in PARAMETER_GROUPS:
            self.write_rows(f"grad_{group}", slots, np.zeros((1, self.group_sizes[group])))
        if "world_to_cube" in values:
            self.set_transforms(slots, np.asarray(values["world_to_cube"])[None])
        step = np.asarray(values.get("step", 0))
        if step.shape != () or step < 0:
            raise ValueError(f"set_object: 'step' must be a non-negative scalar, got {step!r}")
        self._write_small("steps", slots, int(step))
        frozen = np.asarray(values.get("frozen", np.zeros(2, np.int32)))
        if frozen.shape != (2,):
            raise ValueError(f"set_object: 'frozen' must have shape (2,), got {frozen.shape}")
        self._write_small("frozen", slots, (frozen != 0).astype(np.int32))

    def copy_object(self, src_slot: int, dst_slot: int) -> None:
        """Copy parameters, moments, step, frozen flags and transform of one slot into another."""
        if int(src_slot) == int(dst_slot):
            self.check_slots([src_slot], "copy_object")
            return
        self.set_object(dst_slot, self.get_object(src_slot))

    def take_mlps(self, source: "ObjectModels", source_slots, slots) -> None:
        """Copy the MLPs, their AdamW moments, the step counters and frozen flags of rows
        `source_slots` of `source` (a container of another grid layout, equal MLP widths and float
        type: another size class) into rows `slots`; grids and transforms are left alone."""
        slots = self.check_slots(slots, "take_mlps")
        source_slots = source.check_slots(source_slots, "take_mlps (source)")
        if len(slots) != len(source_slots):
            raise ValueError(f"take_mlps: {len(source_slots)} source slots for {len(slots)} slots")
        if source.dtype != self.dtype or (source.spec.geometry_widths, source.spec.color_widths) != \
                (self.spec.geometry_widths, self.spec.color_widths):
            raise ValueError(f"take_mlps: MLP widths {source.spec.geometry_widths}, {source.spec.color_widths} "
                             f"({source.dtype}) do not match {self.spec.geometry_widths}, "
                             f"{self.spec.color_widths} ({self.dtype})")
        for group in ("mlp_geometry", "mlp_color"):
            for name in (group, *_moment_names(group)):
                self.write_rows(name, slots, source.read_rows(name, source_slots))
        for name in ("steps", "frozen"):
            self._write_small(name, slots, source.array(name).to_numpy()[source_slots])

    def numpy_params(self, slot: int) -> dict[str, np.ndarray]:
        """float64 copies for the numpy references: the four groups ([n] each) and world_to_cube [3,4]."""
        values = self.get_object(slot)
        return {name: values[name].astype(np.float64) for name in (*PARAMETER_GROUPS, "world_to_cube")}

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, np.ndarray]:
        """numpy copies of every non-gradient array plus the layout it was written with."""
        state = {name: getattr(self, name).to_numpy() for name in self.state_names}
        state["layout_resolutions"] = np.array(self.spec.resolutions, np.int64)  # () for a frequency model
        state["layout_geometry_widths"] = np.array(self.spec.geometry_widths, np.int64)
        state["layout_color_widths"] = np.array(self.spec.color_widths, np.int64)
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore a state_dict() bit for bit; capacity becomes the saved one, gradients are zeroed.

        The saved layout and dtype must match this container's (no silent casts).
        """
        layout = {"layout_resolutions": self.spec.resolutions,
                  "layout_geometry_widths": self.spec.geometry_widths,
                  "layout_color_widths": self.spec.color_widths}
        missing = sorted((set(self.state_names) | set(layout)) - set(state))
        if missing:
            raise KeyError(f"load_state_dict: missing keys {missing}")
        for key, expected in layout.items():
            if tuple(int(x) for x in np.asarray(state[key]).ravel()) != tuple(expected):
                raise ValueError(f"load_state_dict: {key} = {np.asarray(state[key]).tolist()} does not match "
                                 f"this model's {list(expected)}")
        capacity = int(np.asarray(state["steps"]).shape[0])
        specs = self._array_specs(capacity)
        for name in self.state_names:
            dtype, shape = specs[name]
            array = np.asarray(state[name])
            if array.shape != shape:
                raise ValueError(f"load_state_dict: {name!r} has shape {array.shape}, expected {shape}")
            if array.dtype != self._host_dtype(name):
                raise ValueError(f"load_state_dict: {name!r} has dtype {array.dtype}, "
                                 f"expected {np.dtype(self._host_dtype(name))}")
        self._allocate(capacity)
        for name in self.state_names:
            getattr(self, name).from_numpy(np.ascontiguousarray(state[name]))


def validate_transforms(world_to_cube: np.ndarray, count: int, what: str) -> np.ndarray:
    """[count, 3, 4] float64 finite world->cube maps with invertible A, or a ValueError naming `what`."""
    world_to_cube = np.asarray(world_to_cube, dtype=np.float64)
    if world_to_cube.shape != (count, 3, 4):
        raise ValueError(f"{what} must have shape ({count}, 3, 4), got {world_to_cube.shape}")
    if not np.all(np.isfinite(world_to_cube)):
        raise ValueError(f"{what} contains NaN or inf")
    for index, matrix in enumerate(world_to_cube):
        singular = np.linalg.svd(matrix[:, :3], compute_uv=False)
        if singular[-1] <= 1e-12 * max(singular[0], 1e-300):
            raise ValueError(f"{what}[{index}]: the 3x3 part A is singular (singular values {singular})")
    return world_to_cube
