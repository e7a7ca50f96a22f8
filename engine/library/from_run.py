"""Library entries from a finished reconstruction run (paper §3.3: objects of earlier videos).

Every object model in a run folder's `checkpoint.npz` becomes an entry: the parameters as trained,
the box of the object's record, the category from the run dataset's scene.json (when it has one),
and a cloud and descriptor from renders of the model (`render_image`) at a few of the object's own
keyframe poses, read from the checkpoint's frame store. Entries are expressed in the object's
frame: x_object = rotation x_world + translation of its record (identity for objects the run
started from scratch, so their object frame is the run's world frame).
"""
from __future__ import annotations

import dataclasses
import json
import os
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from engine import checkpoint as checkpoints
from engine.backend import select
from kernels.common.camera import Intrinsics, nearest_rigid
from engine.config import ConfigError, load_config
from engine.datasets import DatasetError, open_sequence, read_scene_json
from engine.library.build import assemble_entry, cloud_from_views
from engine.library.descriptor import HandcraftedDescriptor
from engine.library.fit import INSTANCE, describable, entry_name
from engine.library.model_views import render_model
from engine.library.registration import voxel_size_for
from engine.library.store import ModelParameters, Provenance
from engine.library.views import RenderedView
from engine.objects import ObjectRecord, box_in_cube, cube_transform
from engine.size_classes import class_state_key
from engine.training import ModelGroup

UNKNOWN_CATEGORY = "unknown"
"""Category of objects whose run dataset has no scene.json category for them."""


class RunLibraryError(ValueError):
    """A run folder cannot be turned into library entries (the message names the file)."""


@dataclasses.dataclass(frozen=True)
class RunEntryConfig:
    """How entries are built from a run's object models."""

    views: int = 4
    """Keyframe poses of each object the model is rendered from (spread over its keyframes)."""
    render_scale: float = 1.0
    """Render size as a fraction of the run's image size."""
    min_opacity: float = 0.5
    """A rendered pixel belongs to the object where the accumulated opacity reaches this."""
    observed_depth_tolerance: float = 0.02
    """Metres: a rendered pixel is kept only where the keyframe showed the object (its instance
    mask) and the rendered depth is within this of the measured one. A model trained for a short
    video is right where it was looked at and vague elsewhere (a table's top bled ~5 cm past its
    edges in a 40-frame run), and registration validates the cloud against a new view's mask.
    <= 0 keeps every rendered pixel."""
    backend: str = "cpu"
    """Taichi backend the renders run on ('cpu' or 'gpu')."""


@dataclasses.dataclass
class RunObject:
    """What a run says about one object."""

    instance_id: int
    slot: int
    lower: np.ndarray
    upper: np.ndarray
    T_object_world: np.ndarray
    """[4, 4] world -> object rigid map of the record."""
    keyframe_poses: list[np.ndarray]
    """T_wc of the object's keyframes (and recent frames showing it), world frame."""
    keyframe_slots: list[int]
    """Frame-store slots of those keyframes (same order)."""
    size_class: int = 0
    """Size class whose models hold row `slot` (engine.size_classes)."""


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RunLibraryError(f"{path}: missing (not a reconstruct.py run folder?)") from None
    except (OSError, json.JSONDecodeError) as error:
        raise RunLibraryError(f"{path}: unreadable ({error})") from None


def _dataset_info(resolved: dict, store_shape: tuple[int, int], where: Path):
    """(intrinsics, instance id -> category) from the run's dataset; a pinhole guess and no
    categories when the dataset is gone or has no scene.json."""
    dataset = Path(resolved.get("dataset", {}).get("path", ""))
    scene_json = dataset / "scene.json"
    if scene_json.is_file():
        try:
            metadata = read_scene_json(scene_json)
            return metadata.intrinsics, {o.instance_id: o.category for o in metadata.objects}
        except DatasetError as error:
            warnings.warn(f"{scene_json}: unreadable ({error}); categories set to {UNKNOWN_CATEGORY!r}")
    try:
        intrinsics = open_sequence(dataset, layout=resolved["dataset"].get("layout", "auto")).intrinsics
    except Exception as error:  # noqa: BLE001 - any failure to reopen the dataset means: fall back
        height, width = store_shape
        focal = (height / 2) / np.tan(np.radians(30.0))
        intrinsics = Intrinsics(focal, focal, width / 2 - 0.5, height / 2 - 0.5, width, height)
        warnings.warn(f"{where}: cannot reopen the run dataset {dataset} ({error}); rendering with a 60 degree "
                      f"pinhole guess, categories {UNKNOWN_CATEGORY!r}")
    return intrinsics, {}


def run_objects(header: dict, store: dict) -> list[RunObject]:
    """The objects of a checkpoint header, with the world poses of their keyframes (store slots)."""
    mapper = header["mapper"]
    keyframes = mapper.get("keyframes", {})
    poses = np.asarray(store["pose"], np.float64)
    objects = []
    for data in sorted(mapper["records"], key=lambda r: r["instance_id"]):
        record = ObjectRecord.from_json(data)
        slots = [int(ref[0]) for ref in keyframes.get("buffers", {}).get(str(record.instance_id), [])]
        slots += [int(slot) for slot, _, boxes in keyframes.get("recent", []) if str(record.instance_id) in boxes]
        unique = list(dict.fromkeys(s for s in slots if 0 <= s < len(poses)))
        T_object_world = np.eye(4)
        T_object_world[:3, :3], T_object_world[:3, 3] = record.rotation, record.translation
        objects.append(RunObject(record.instance_id, record.slot, record.lower, record.upper, T_object_world,
                                 [poses[s] for s in unique], unique, record.size_class))
    return objects


def model_views(kernels, models, slot: int, poses_world, T_object_world: np.ndarray, intrinsics: Intrinsics,
                min_opacity: float = 0.5, box_cube=None, observed=None, depth_tolerance: float = 0.02):
    """RenderedViews (object-frame poses, instance 1 where opacity >= min_opacity) of one model,
    sampled only inside box_cube (the object's box in its cube coordinates; default the cube).

    observed: per pose (measured depth [H, W], object mask [H, W]) of the keyframe, any size (resampled
    to the render's by nearest pixel); a rendered pixel is then kept only inside the mask and within
    depth_tolerance of the measured depth (RunEntryConfig.observed_depth_tolerance)."""
    views = []
    for index, T_wc in enumerate(poses_world):
        colour, depth, seen = render_model(kernels, models, slot, T_wc, intrinsics, min_opacity, box_cube=box_cube)
        if observed is not None:
            measured, mask = (_nearest_resize(np.asarray(a), depth.shape) for a in observed[index])
            seen &= mask.astype(bool) & (measured > 0) & (np.abs(depth - measured) <= depth_tolerance)
            colour, depth = np.where(seen[..., None], colour, 0).astype(np.float32), np.where(seen, depth, 0)
        views.append(RenderedView(rgb=colour, depth=depth, instance=seen.astype(np.int32) * INSTANCE,
                                  T_wc=nearest_rigid(T_object_world @ T_wc), intrinsics=intrinsics))
    return views


def _nearest_resize(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    if image.shape[:2] == tuple(shape):
        return image
    rows = np.minimum((np.arange(shape[0]) + 0.5) * image.shape[0] / shape[0], image.shape[0] - 1).astype(int)
    cols = np.minimum((np.arange(shape[1]) + 0.5) * image.shape[1] / shape[1], image.shape[1] - 1).astype(int)
    return image[rows][:, cols]


def _spread(items: list, count: int) -> list:
    if len(items) <= count:
        return list(items)
    return [items[int(i)] for i in np.round(np.linspace(0, len(items) - 1, count)).astype(int)]


def entries_from_run(run_dir: str | os.PathLike, config: RunEntryConfig = RunEntryConfig(), descriptor=None,
                     name_prefix: str | None = None,
                     on_object: Callable[[int, str], None] | None = None) -> list:
    """One LibraryEntry per object model of a reconstruct.py run folder (config.json + checkpoint.npz).

    Objects without keyframes, or whose model renders too few pixels above `min_opacity` from
    every pose for the descriptor, are skipped with a warning (no surface to register against).
    on_object(instance_id, status) reports progress.
    """
    run_dir = Path(run_dir)
    resolved = _read_json(run_dir / "config.json")
    if resolved.get("method", "ours") != "ours":
        raise RunLibraryError(f"{run_dir / 'config.json'}: method {resolved.get('method')!r} has no object models")
    try:
        mapper = load_config(resolved["mapper"])
    except (KeyError, ConfigError) as error:
        raise RunLibraryError(f"{run_dir / 'config.json'}: bad mapper config ({error})") from None
    try:
        arrays, header = checkpoints.load(run_dir / "checkpoint.npz")
    except checkpoints.CheckpointError as error:
        raise RunLibraryError(str(error)) from None
    select(config.backend, warp=False)
    groups = {}
    for size_class, spec in enumerate(mapper.model.class_specs(mapper.sampling.samples_per_ray)):
        if class_state_key(size_class) not in arrays:
            continue
        groups[size_class] = ModelGroup(spec, mapper.dtype, mapper.sampling.rays_per_object, capacity=1)
        try:
            groups[size_class].models.load_state_dict(arrays[class_state_key(size_class)])
        except (KeyError, ValueError) as error:
            raise RunLibraryError(f"{run_dir / 'checkpoint.npz'}: object models of size class {size_class} do not "
                                  f"match config.json ({error})") from None
    store = arrays["store"]
    intrinsics, categories = _dataset_info(resolved, tuple(np.asarray(store["rgb"]).shape[1:3]), run_dir)
    if config.render_scale != 1.0:
        intrinsics = intrinsics.scaled(config.render_scale)
    descriptor = descriptor or HandcraftedDescriptor()
    prefix = name_prefix or run_dir.resolve().name
    entries = []
    for obj in run_objects(header, store):
        if obj.size_class not in groups:
            raise RunLibraryError(f"{run_dir / 'checkpoint.npz'}: no models of size class {obj.size_class}, which "
                                  f"holds object {obj.instance_id}")
        group = groups[obj.size_class]
        models, kernels, spec = group.models, group.kernels, group.spec
        if not obj.keyframe_poses:
            warnings.warn(f"{run_dir}: object {obj.instance_id} has no keyframe in the checkpoint; skipped")
            if on_object is not None:
                on_object(obj.instance_id, "skipped")
            continue
        object_to_cube = cube_transform(obj.lower, obj.upper)
        chosen = _spread(list(range(len(obj.keyframe_poses))), config.views)
        observed = None
        if config.observed_depth_tolerance > 0:
            observed = [(store["depth"][obj.keyframe_slots[i]], store["instance"][obj.keyframe_slots[i]] == obj.instance_id)
                        for i in chosen]
        views = model_views(kernels, models, obj.slot, [obj.keyframe_poses[i] for i in chosen], obj.T_object_world,
                            intrinsics, config.min_opacity, box_in_cube(object_to_cube, obj.lower, obj.upper),
                            observed, config.observed_depth_tolerance)
        views = describable(views, descriptor)
        if not views:
            warnings.warn(f"{run_dir}: object {obj.instance_id}: its model renders too few pixels above opacity "
                          f"{config.min_opacity} from every keyframe pose to be described; skipped")
            if on_object is not None:
                on_object(obj.instance_id, "skipped")
            continue
        values = models.get_object(obj.slot)
        model = ModelParameters.from_object(values, spec, object_to_cube=object_to_cube)
        cloud = cloud_from_views(views, voxel_size_for(obj.upper - obj.lower))
        entries.append(assemble_entry(entry_name(f"{prefix}_obj{obj.instance_id}"),
                                      categories.get(obj.instance_id, UNKNOWN_CATEGORY), model, obj.lower, obj.upper,
                                      cloud, views, Provenance.from_run(run_dir.resolve(), obj.instance_id),
                                      descriptor))
        if on_object is not None:
            on_object(obj.instance_id, "built")
    return entries
