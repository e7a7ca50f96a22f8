"""scene.json (format 'priormap-sequence', version 1): parse and validate, naming the bad field.

Written by the scene generator next to the vMAP Replica files; paths inside are relative to the
folder holding scene.json and come back as absolute Paths.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from engine.datasets.errors import DatasetError
from engine.datasets.sequence import ObjectInfo
from kernels.common.camera import Intrinsics, check_rigid

FORMAT = "priormap-sequence"
VERSIONS = (1,)


@dataclasses.dataclass(frozen=True)
class SceneMetadata:
    """Everything scene.json says about a sequence."""

    intrinsics: Intrinsics
    """Intrinsics (with width, height) of every image."""
    fps: float
    """Frames per second of the video."""
    num_frames: int
    """Number of frames the files must hold."""
    depth_scale: float
    """Depth PNG value per metre."""
    class_names: dict[int, str]
    """Class id -> name."""
    background_classes: set[int]
    """Class ids modelled as background."""
    objects: list[ObjectInfo]
    """Ground-truth objects."""
    scene_mesh: Path | None
    """Absolute path of the GT scene mesh, or None."""
    generator: dict[str, Any]
    """Free-form generator settings (seed, preset, ...)."""


class _Fields:
    """Typed field access that raises DatasetError naming the field path."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, field: str, reason: str) -> DatasetError:
        return DatasetError(self.path, None, f"field '{field}': {reason}")

    def get(self, mapping: dict, key: str, prefix: str = "", required: bool = True, default: Any = None) -> Any:
        field = f"{prefix}{key}"
        if not isinstance(mapping, dict):
            raise self.fail(prefix.rstrip("."), f"must be an object, got {type(mapping).__name__}")
        if key not in mapping:
            if required:
                raise self.fail(field, "missing")
            return default
        return mapping[key]

    def integer(self, value: Any, field: str, minimum: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(field, f"must be an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.fail(field, f"must be >= {minimum}, got {value}")
        return value

    def number(self, value: Any, field: str, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise self.fail(field, f"must be a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.fail(field, f"must be positive, got {value}")
        return float(value)

    def string(self, value: Any, field: str) -> str:
        if not isinstance(value, str) or not value:
            raise self.fail(field, f"must be a non-empty string, got {value!r}")
        return value

    def listing(self, value: Any, field: str) -> list:
        if not isinstance(value, list):
            raise self.fail(field, f"must be a list, got {type(value).__name__}")
        return value

    def relative_path(self, value: Any, field: str) -> Path:
        return (self.path.parent / self.string(value, field)).resolve()


def read_scene_json(path: Path) -> SceneMetadata:
    """Parse and validate a scene.json file."""
    if not path.is_file():
        raise DatasetError(path, None, "file not found")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DatasetError(path, None, f"cannot parse JSON ({type(error).__name__}: {error})") from error
    f = _Fields(path)
    if not isinstance(data, dict):
        raise DatasetError(path, None, f"top level must be a JSON object, got {type(data).__name__}")
    if f.get(data, "format") != FORMAT:
        raise f.fail("format", f"must be {FORMAT!r}, got {data['format']!r}")
    version = f.integer(f.get(data, "version"), "version")
    if version not in VERSIONS:
        raise f.fail("version", f"version {version} is not supported (this reader knows {list(VERSIONS)})")

    width = f.integer(f.get(data, "width"), "width", minimum=1)
    height = f.integer(f.get(data, "height"), "height", minimum=1)
    camera = f.get(data, "intrinsics")
    focal_and_centre = {key: f.number(f.get(camera, key, "intrinsics."), f"intrinsics.{key}",
                                      positive=key in ("fx", "fy")) for key in ("fx", "fy", "cx", "cy")}
    intrinsics = Intrinsics(width=width, height=height, **focal_and_centre)

    class_names: dict[int, str] = {}
    for n, entry in enumerate(f.listing(f.get(data, "classes"), "classes")):
        class_id = f.integer(f.get(entry, "id", f"classes[{n}]."), f"classes[{n}].id", minimum=0)
        if class_id in class_names:
            raise f.fail(f"classes[{n}].id", f"class id {class_id} listed twice")
        class_names[class_id] = f.string(f.get(entry, "name", f"classes[{n}]."), f"classes[{n}].name")

    background_classes = set()
    for n, class_id in enumerate(f.listing(f.get(data, "background_classes"), "background_classes")):
        class_id = f.integer(class_id, f"background_classes[{n}]")
        if class_id not in class_names:
            raise f.fail(f"background_classes[{n}]", f"class {class_id} is not in 'classes'")
        background_classes.add(class_id)

    objects: list[ObjectInfo] = []
    for n, entry in enumerate(f.listing(f.get(data, "objects"), "objects")):
        prefix = f"objects[{n}]."
        instance_id = f.integer(f.get(entry, "instance_id", prefix), prefix + "instance_id", minimum=1)
        if any(o.instance_id == instance_id for o in objects):
            raise f.fail(prefix + "instance_id", f"instance id {instance_id} listed twice")
        class_id = f.integer(f.get(entry, "class_id", prefix), prefix + "class_id", minimum=0)
        if class_id not in class_names:
            raise f.fail(prefix + "class_id", f"class {class_id} is not in 'classes'")
        pose = f.get(entry, "T_world_object", prefix)
        try:
            pose = check_rigid(np.array(pose, dtype=np.float64), prefix + "T_world_object")
        except (ValueError, TypeError) as error:
            raise f.fail(prefix + "T_world_object", f"must be a rigid 4x4 matrix ({error})") from error
        moved = f.get(entry, "moved", prefix, required=False, default=False)
        if not isinstance(moved, bool):
            raise f.fail(prefix + "moved", f"must be true or false, got {moved!r}")
        canonical = f.get(entry, "canonical_mesh", prefix, required=False)
        objects.append(ObjectInfo(
            instance_id=instance_id, class_id=class_id,
            category=f.string(f.get(entry, "category", prefix), prefix + "category"),
            name=f.string(f.get(entry, "name", prefix), prefix + "name"),
            mesh=f.relative_path(f.get(entry, "mesh", prefix), prefix + "mesh"),
            canonical_mesh=None if canonical is None else f.relative_path(canonical, prefix + "canonical_mesh"),
            T_world_object=pose, moved=moved))

    scene_mesh = f.get(data, "scene_mesh", required=False)
    generator = f.get(data, "generator", required=False, default={})
    if not isinstance(generator, dict):
        raise f.fail("generator", f"must be an object, got {type(generator).__name__}")
    return SceneMetadata(
        intrinsics=intrinsics,
        fps=f.number(f.get(data, "fps"), "fps", positive=True),
        num_frames=f.integer(f.get(data, "num_frames"), "num_frames", minimum=1),
        depth_scale=f.number(f.get(data, "depth_scale"), "depth_scale", positive=True),
        class_names=class_names, background_classes=background_classes, objects=objects,
        scene_mesh=None if scene_mesh is None else f.relative_path(scene_mesh, "scene_mesh"),
        generator=generator)
