"""Fit one object model to RGB-D + mask views known up front, and build library entries from meshes.

Paper (supplementary, "Constructing the object library"): an object model is fitted to ~40 renders
of a mesh with the mapper's losses and optimiser, except that every input is known from the start,
so each step samples rays from all views (no online keyframe policy); 500 steps, the model at the
last step is stored. `fit_object` does exactly that with the mapper's own pieces: the views go to a
`FrameStore` once, every step builds the keyframe schedule directly (all views, or a seeded random
subset), then sampler -> train_step -> AdamW, as `Mapper._optimise`.

`fit_mesh_entry` renders a mesh (through the injected `MeshRendererFactory`, `engine.library.views`:
MuJoCo from tools/build_library.py, the open3d ray caster by default), fits a model to the renders
and assembles the entry (cloud back-projected from the renders, FPFH, descriptor, the
render poses as keyframes). `mesh_sources` lists the meshes of a generated scene or given files.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from engine.camera import Intrinsics, check_rigid
from engine.config import MapperConfig

INSTANCE = 1
"""Instance id the fitted object has in the views uploaded to the frame store."""


class FitView(NamedTuple):
    """One input view of the object to fit; all views of a fit share one image size and intrinsics."""

    rgb: np.ndarray
    """float [H, W, 3] in [0, 1]."""
    depth: np.ndarray
    """float [H, W] planar depth, metres; 0 = invalid."""
    mask: np.ndarray
    """bool [H, W]: pixels of the object."""
    T_wc: np.ndarray
    """[4, 4] camera -> object-frame pose (OpenCV axes)."""
    intrinsics: Intrinsics


def views_from_rendered(views, instance_id: int = INSTANCE) -> list[FitView]:
    """FitViews of `engine.library.views.RenderedView`s, the object being `instance_id`."""
    return [FitView(v.rgb, v.depth, v.instance == instance_id, v.T_wc, v.intrinsics) for v in views]


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """How one object model is fitted to views known up front."""

    steps: int = 500
    """Optimisation steps (paper: 500)."""
    rays_per_step: int | None = None
    """Training rays per step, spread evenly over the step's views; None = the mapper's
    `sampling.rays_per_object` (paper: 9600)."""
    views_per_step: int = 0
    """Views sampled at each step; 0 = all of them (the paper's choice)."""
    seed: int = 0
    """Seed of the initial model and of every ray draw."""
    mapper: MapperConfig = dataclasses.field(default_factory=MapperConfig)
    """Model sizes, samples per ray, surface band, 2D box enlargement, loss weights, learning rates,
    weight decay, dtype and backend: the mapper's (defaults are the paper's)."""

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"FitConfig.steps must be >= 1, got {self.steps}")
        if self.rays_per_step is not None and self.rays_per_step < 1:
            raise ValueError(f"FitConfig.rays_per_step must be >= 1, got {self.rays_per_step}")
        if self.views_per_step < 0:
            raise ValueError(f"FitConfig.views_per_step must be >= 0 (0 = all), got {self.views_per_step}")

    @property
    def rays(self) -> int:
        return self.mapper.sampling.rays_per_object if self.rays_per_step is None else self.rays_per_step


def _checked_views(views: Sequence) -> list[FitView]:
    if len(views) == 0:
        raise ValueError("fit_object: no views given")
    checked = []
    first = FitView(*views[0])
    for index, view in enumerate(views):
        view = FitView(*view)
        where = f"fit_object view {index}"
        if not isinstance(view.intrinsics, Intrinsics):
            raise ValueError(f"{where}: intrinsics must be engine.camera.Intrinsics, got {type(view.intrinsics)}")
        if view.intrinsics != first.intrinsics:
            raise ValueError(f"{where}: intrinsics {view.intrinsics} differ from view 0's {first.intrinsics} "
                             f"(one fit takes views of one camera)")
        shape = view.intrinsics.shape
        rgb, depth, mask = np.asarray(view.rgb), np.asarray(view.depth), np.asarray(view.mask)
        if rgb.shape != shape + (3,) or depth.shape != shape or mask.shape != shape:
            raise ValueError(f"{where}: rgb {rgb.shape}, depth {depth.shape}, mask {mask.shape} do not match the "
                             f"intrinsics' image size {shape}")
        if mask.dtype != bool:
            raise ValueError(f"{where}: mask must be bool, got {mask.dtype}")
        if not (np.all(np.isfinite(rgb)) and np.all(np.isfinite(depth))) or depth.min() < 0:
            raise ValueError(f"{where}: rgb/depth contain NaN, inf or negative depth")
        checked.append(FitView(rgb, depth, mask, check_rigid(view.T_wc, f"{where} T_wc"), view.intrinsics))
    return checked


def _adamw_config(mapper: MapperConfig):
    from kernels.taichi.adamw import AdamWConfig

    optim = mapper.optim
    return AdamWConfig(lr_grids=optim.grid_lr, lr_mlps=optim.mlp_lr, weight_decay_grids=optim.weight_decay,
                       weight_decay_mlps=optim.weight_decay, beta1=optim.beta1, beta2=optim.beta2, eps=optim.eps)


def fit_object(views: Sequence, box_lower, box_upper, config: FitConfig = FitConfig(),
               on_step: Callable[[int, float], None] | None = None) -> dict:
    """Fit a fresh object model to `views` (FitView or (rgb, depth, mask, T_wc, intrinsics) tuples).

    The model's cube is `cube_transform(box_lower, box_upper)` of the views' frame (metres).
    Views whose mask is empty are skipped (they carry nothing about the object). on_step(step,
    total_loss) is called after every step (progress bars).

    Returns {"object": ObjectModels.get_object dict (parameters, moments, world_to_cube),
    "world_to_cube": [3, 4], "spec": ModelSpec, "loss": final total loss,
    "loss_history": [steps, 4] (depth, colour, mask, total) of every step}.
    """
    import taichi as ti

    from engine.backend import select
    from engine.keyframes import FrameStore, enlarged_boxes
    from engine.objects import cube_transform
    from kernels.host.losses import LossConfig as KernelLossConfig
    from kernels.taichi.adamw import adamw_step
    from kernels.taichi.field import build_kernels
    from kernels.taichi.params import ObjectModels
    from kernels.taichi.sampler import RayBatch, build_sampler

    views = _checked_views(views)
    mapper = config.mapper
    select(mapper.backend, warp=False)
    dtype = ti.f64 if mapper.dtype == "f64" else ti.f32
    sampling = mapper.sampling
    spec = mapper.model.spec(sampling.samples_per_ray)
    world_to_cube = cube_transform(box_lower, box_upper)

    intrinsics = views[0].intrinsics
    store = FrameStore(intrinsics.height, intrinsics.width, capacity=len(views))
    slots, boxes = [], []
    for index, view in enumerate(views):
        instance = view.mask.astype(np.int32) * INSTANCE
        box = enlarged_boxes(instance, [INSTANCE], sampling).get(INSTANCE)
        if box is None:
            continue
        rgb_u8 = np.clip(np.rint(np.asarray(view.rgb, np.float64) * 255.0), 0, 255).astype(np.uint8)
        slot = store.add(index, rgb_u8, np.asarray(view.depth, np.float32), instance, view.T_wc)
        store.retain(slot)
        slots.append(slot)
        boxes.append(box)
    if not slots:
        raise ValueError("fit_object: every view's mask is empty; nothing to fit")
    slots, boxes = np.array(slots, np.int32), np.array(boxes, np.int32)
    per_step = len(slots) if config.views_per_step == 0 else min(config.views_per_step, len(slots))

    models = ObjectModels(spec, dtype, capacity=1)
    models.initialise([0], seed=config.seed)
    models.set_transform(0, world_to_cube)
    kernels = build_kernels(spec, dtype)
    sampler = build_sampler(spec.samples_per_ray, dtype)
    batch = RayBatch(1, config.rays, spec.samples_per_ray, dtype)
    loss_config = KernelLossConfig(color_weight=mapper.loss.color_weight, mask_weight=mapper.loss.mask_weight,
                                   depth_variance_epsilon=mapper.loss.depth_variance_eps_m2)
    adamw = _adamw_config(mapper)
    object_ids, model_slots = np.array([INSTANCE], np.int32), np.array([0], np.int32)
    slots_device = ti.ndarray(ti.i32, (1,))
    slots_device.from_numpy(model_slots)
    active = np.ones(1, np.int32)
    sigma = sampling.surface_band_m / 3.0
    history = np.zeros((config.steps, 4))
    for step in range(config.steps):
        if per_step == len(slots):
            chosen = np.arange(len(slots))
        else:
            chosen = np.sort(np.random.default_rng([config.seed, step, 31]).choice(len(slots), per_step,
                                                                                  replace=False))
        sampler(*store.arrays(), slots[chosen][None], boxes[chosen][None], object_ids, model_slots,
                models.world_to_cube, intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, sigma,
                config.seed & 0xFFFFFFFF, step & 0xFFFFFFFF, sampling.near_limit_m, *batch.arrays())
        terms = kernels.train_step(models.grid_shape, models.grid_color, models.mlp_geometry, models.mlp_color,
                                   models.world_to_cube, models.grad_grid_shape, models.grad_grid_color,
                                   models.grad_mlp_geometry, models.grad_mlp_color, slots_device, *batch.arrays(),
                                   config=loss_config)
        history[step] = terms.to_numpy()[0]
        adamw_step(models, active, adamw)
        if on_step is not None:
            on_step(step, float(history[step, 3]))
    values = models.get_object(0)
    return {"object": values, "world_to_cube": np.asarray(values["world_to_cube"], np.float64), "spec": spec,
            "loss": float(history[-1, 3]), "loss_history": history}


# ---------------------------------------------------------------------------------------- meshes
@dataclasses.dataclass(frozen=True)
class MeshSource:
    """One mesh to turn into a library entry."""

    name: str
    """Entry name (letters, digits, '_', '.', '-')."""
    category: str
    """Semantic category of the object."""
    mesh_path: Path
    """Mesh file, object frame, metres."""


def entry_name(text: str) -> str:
    """`text` made into a valid entry name (other characters become '_')."""
    name = "".join(c if c.isalnum() or c in "_.-" else "_" for c in str(text)).lstrip("_.-")
    if not name:
        raise ValueError(f"cannot make a library entry name from {text!r}")
    return name[:128]


def _scene_json(path: Path) -> Path | None:
    """scene.json of a sequence folder, or of the first sequence (sorted) of a generated scene folder."""
    if (path / "scene.json").is_file():
        return path / "scene.json"
    candidates = sorted(p for p in path.glob("*/scene.json") if p.is_file())
    return candidates[0] if candidates else None


def mesh_sources(paths: Sequence[str | os.PathLike], category: str | None = None) -> list[MeshSource]:
    """Meshes to build entries of: every object of a generated scene (or sequence) folder that has a
    canonical mesh (scene.json objects[].canonical_mesh, .category), and mesh files (`category` required)."""
    from engine.datasets import read_scene_json

    sources = []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            scene_json = _scene_json(path)
            if scene_json is None:
                raise ValueError(f"{path}: neither a mesh file nor a scene/sequence folder with scene.json")
            metadata = read_scene_json(scene_json)
            scene = scene_json.resolve().parent.parent.name  # <scene>/<sequence>/scene.json
            with_mesh = [o for o in metadata.objects if o.canonical_mesh is not None]
            if not with_mesh:
                raise ValueError(f"{scene_json}: no object has a canonical_mesh")
            for info in with_mesh:
                if not info.canonical_mesh.is_file():
                    raise ValueError(f"{scene_json}: canonical mesh of object {info.instance_id} "
                                     f"({info.canonical_mesh}) not found")
                sources.append(MeshSource(entry_name(f"{scene}_{info.name}_obj{info.instance_id}"), info.category,
                                          info.canonical_mesh))
        elif path.is_file():
            if not category:
                raise ValueError(f"{path}: a mesh file needs --category")
            sources.append(MeshSource(entry_name(path.stem), category, path))
        else:
            raise ValueError(f"{path}: no such file or folder")
    names = [s.name for s in sources]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"entry names {duplicates} occur more than once; rename the mesh files")
    return sources


DEFAULT_COLOUR = (0.7, 0.7, 0.7)
"""Flat colour (RGB in [0, 1]) of meshes without texture or vertex colours."""


def load_textured_mesh(path: str | os.PathLike):
    """(trimesh, uv [V, 2] or None, texture uint8 [h, w, 3] or None, flat colour) of a mesh file.

    A texture is used when trimesh loads one with per-vertex UVs (OBJ + material, as the generator's
    canonical meshes `meshes/canonical/obj_<id>.obj` + `.mtl` + `.png`); otherwise the mean vertex
    colour (if any) or DEFAULT_COLOUR is the flat colour.
    """
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as error:  # noqa: BLE001 - any loader failure is one clear error naming the file
        raise ValueError(f"{path}: cannot load mesh ({error})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: no triangles")
    uv = texture = None
    colour = DEFAULT_COLOUR
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals) and visual.uv is not None and \
            len(visual.uv) == len(mesh.vertices) and getattr(visual.material, "image", None) is not None:
        image = np.asarray(visual.material.image.convert("RGB"))
        uv, texture = np.clip(np.asarray(visual.uv, np.float64), 0.0, 1.0), image.astype(np.uint8)
    elif isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "vertex":
        colour = tuple(np.asarray(visual.vertex_colors, np.float64)[:, :3].mean(axis=0) / 255.0)
    return mesh, uv, texture, colour


@dataclasses.dataclass(frozen=True)
class MeshFitConfig:
    """How a library entry is built from a mesh: renders, fit, cloud."""

    views: int = 40
    """Rendered views around the object (paper: 40); they are the fitting inputs, the descriptor
    views and the stored keyframes."""
    image_size: int = 256
    """Side of the square renders, pixels (paper: 1024; 256 keeps a CPU build tractable)."""
    fov_y_deg: float = 45.0
    """Field of view of the renders, degrees."""
    distance_factor: float = 2.5
    """Camera distance from the box centre, x the largest box side."""
    elevation_deg: tuple[float, float] = (-30.0, 70.0)
    """Camera elevation range, degrees above the object's horizontal plane (below too: the library
    model should know the underside where a mesh has one)."""
    box_margin_frac: float = 0.1
    """The fitted cube's box is the mesh bounds grown by this fraction of their extent (half on each
    side), as the mapper grows object boxes (paper: 10 %)."""
    fit: FitConfig = dataclasses.field(default_factory=FitConfig)
    """Steps, rays, seed, model and optimiser settings of the fit; its seed also places the views."""


def describable(views, descriptor) -> list:
    """The RenderedViews whose object mask (instance 1) is large enough for `descriptor` to describe."""
    min_pixels = getattr(getattr(descriptor, "config", None), "min_mask_pixels", 1)
    return [view for view in views if int(np.count_nonzero(view.instance == INSTANCE)) >= min_pixels]


def fit_mesh_entry(source: MeshSource, config: MeshFitConfig = MeshFitConfig(), descriptor=None,
                   on_step: Callable[[int, float], None] | None = None, renderer_factory=None):
    """A LibraryEntry of one mesh: renders -> fitted model -> cloud, FPFH, descriptor, keyframes.

    renderer_factory: `engine.library.views.MeshRendererFactory` drawing the renders (None: the open3d
    ray caster); open meshes are rendered one-sided (`render_mesh_views`). Everything is in the mesh's frame. The cloud is back-projected from the renders' depth (the
    surface the model was fitted to; `engine.library.build.cloud_from_views`). Renders showing too
    little of the object for the descriptor are left out of the fit, the keyframes and the descriptor.
    """
    from engine.library.build import MeshEntryConfig, assemble_entry, cloud_from_views, render_mesh_views
    from engine.library.descriptor import HandcraftedDescriptor
    from engine.library.registration import voxel_size_for
    from engine.library.store import ModelParameters, Provenance

    mesh, uv, texture, colour = load_textured_mesh(source.mesh_path)
    render = MeshEntryConfig(views=config.views, distance_factor=config.distance_factor,
                             elevation_deg=config.elevation_deg, image_width=config.image_size,
                             image_height=config.image_size, fov_y_deg=config.fov_y_deg, seed=config.fit.seed)
    descriptor = descriptor or HandcraftedDescriptor()
    seen = describable(render_mesh_views(mesh, uv, texture, render, colour=colour, renderer_factory=renderer_factory),
                       descriptor)
    if not seen:
        raise ValueError(f"{source.mesh_path}: no render shows enough of the mesh to describe it "
                         f"(renders of {config.image_size} px too small?)")
    lower, upper = (np.asarray(b, np.float64) for b in mesh.bounds)
    margin = 0.5 * config.box_margin_frac * (upper - lower)
    lower, upper = lower - margin, upper + margin
    fitted = fit_object(views_from_rendered(seen), lower, upper, config.fit, on_step=on_step)
    model = ModelParameters.from_object(fitted["object"], fitted["spec"])
    cloud = cloud_from_views(seen, voxel_size_for(upper - lower))
    entry = assemble_entry(source.name, source.category, model, lower, upper, cloud, seen,
                           Provenance.from_mesh(source.mesh_path), descriptor)
    return entry, fitted
