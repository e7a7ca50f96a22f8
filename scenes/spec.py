"""Scene specs: JSON files (scenes/presets/*.json or user files) parsed into validated dataclasses.

A spec describes a rectangular room and the objects in it:

```json
{"name": "tabletop",
 "room": {"size": [4.0, 3.5], "wall_height": 2.6},
 "objects": [
   {"name": "table_1", "category": "table", "position": [0, 0], "yaw_deg": 0},
   {"category": "mug", "count": 3, "on": "table_1"},
   {"name": "bunny", "mesh": "meshes/bunny.obj", "texture": "meshes/bunny.png", "scale": 0.8,
    "category": "toy", "on": "table_1", "region": [[-0.3, -0.2], [0.3, 0.2]]}
 ],
 "rearrange": {"move": ["mug_2"], "count": 2}}
```

Fields of an object (metres, degrees):
- `category` (a category of `scenes.assets.CATEGORIES`) or `mesh` (a user mesh, .obj/.ply/.stl/.glb, path
  relative to the spec file) with optional `texture` (image), `scale` and `category` (a key of
  `scenes.assets.CATEGORY_CLASS_IDS`, default 'user').
- `name`: unique; default `<category>_<k>` with k counting from 1 per category; `count` > 1 makes
  `count` objects named `<name>_<k>` (or `<category>_<k>`).
- `on`: `"floor"` (default) or the name of an earlier object to stand on (its top face).
- `position`: `[x, y]` in the support's frame (world frame for the floor) or `[x, y, z]` world
  coordinates for a fully explicit pose (then `on` is not allowed); default random.
- `region`: `[[xmin, ymin], [xmax, ymax]]` in the support's frame limiting random positions.
- `yaw_deg`: number or `"random"` (default).
- `rpy_deg`: `[roll, pitch, yaw]` (degrees; R = Rz(yaw) Ry(pitch) Rx(roll), world axes) or
  `quaternion`: `[w, x, y, z]`: a full rotation, for lying or flipped objects (instead of
  `yaw_deg`). Roll and pitch tilt the mesh before placement (it then rests on its lowest point;
  the object frame of the GT is the tilted mesh's), the yaw turns it about z as `yaw_deg` does.
`rearrange` (optional, used by the rearranged variant): `move` names objects to move, `count` the
total number of objects moved (default max(1, len(move)), random extra ones are tabletop objects).
The room is centred at the origin, floor at z = 0, walls at x = ±size[0]/2, y = ±size[1]/2.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

from scenes import assets

PRESET_DIR = Path(__file__).resolve().parent / "presets"
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb")
_OBJECT_KEYS = {"name", "category", "mesh", "texture", "scale", "count", "on", "position", "region", "yaw_deg",
                "rpy_deg", "quaternion"}
_TOP_KEYS = {"name", "room", "objects", "rearrange", "description"}


class SpecError(ValueError):
    """A scene spec is malformed; the message names the file and the field."""


@dataclasses.dataclass(frozen=True)
class RoomSpec:
    size: tuple[float, float] = (4.0, 4.0)
    """Room interior extent along world x and y, metres (walls at ±size/2)."""
    wall_height: float = 2.6
    """Height of the walls, metres."""


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    name: str
    """Unique object name (used by `on` and `rearrange.move`)."""
    category: str
    """Category label; an asset category unless `mesh` is given."""
    mesh: Path | None = None
    """User mesh file (absolute path), or None for a procedural asset of `category`."""
    texture: Path | None = None
    """Texture image for the user mesh (absolute path), or None."""
    scale: float = 1.0
    """Uniform scale applied to the user mesh (its units -> metres)."""
    on: str = "floor"
    """Support: 'floor' or the name of an object defined earlier in the spec."""
    position: tuple[float, ...] | None = None
    """[x, y] in the support frame, [x, y, z] world (explicit pose), or None for random."""
    region: tuple[tuple[float, float], tuple[float, float]] | None = None
    """[[xmin, ymin], [xmax, ymax]] in the support frame bounding random positions, or None."""
    yaw_deg: float | None = None
    """Rotation about world z in degrees, or None for random."""
    tilt: tuple[tuple[float, float, float], ...] | None = None
    """3x3 rotation applied to the mesh before placement (the roll/pitch part of `rpy_deg` or
    `quaternion`; its yaw is `yaw_deg`), or None for upright."""


@dataclasses.dataclass(frozen=True)
class RearrangeSpec:
    move: tuple[str, ...] = ()
    """Names of objects that must move in the rearranged variant."""
    count: int = 0
    """Total number of objects to move (>= len(move)); 0 means max(1, len(move))."""


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    name: str
    """Scene name (the preset name or the file stem)."""
    source: str
    """Where the spec came from (file path or '<dict>'), used in error messages."""
    room: RoomSpec
    objects: tuple[ObjectSpec, ...]
    rearrange: RearrangeSpec


def preset_path(name: str) -> Path:
    path = PRESET_DIR / f"{name}.json"
    if not path.is_file():
        known = sorted(p.stem for p in PRESET_DIR.glob("*.json"))
        raise SpecError(f"unknown preset {name!r} (known presets: {', '.join(known)})")
    return path


def load_spec(source: str | os.PathLike | dict) -> SceneSpec:
    """Parse a preset name, a JSON file path or an already-parsed dict into a validated SceneSpec."""
    if isinstance(source, dict):
        return parse_spec(source, origin="<dict>", base_dir=Path.cwd(), default_name="scene")
    text = os.fspath(source)
    path = Path(text)
    if not path.suffix and os.sep not in text and not path.exists():
        path = preset_path(text)
    if not path.is_file():
        raise SpecError(f"{path}: scene spec file not found")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise SpecError(f"{path}: invalid JSON at line {error.lineno} column {error.colno}: {error.msg}") from None
    return parse_spec(data, origin=str(path), base_dir=path.parent, default_name=path.stem)


def parse_spec(data: Any, *, origin: str, base_dir: Path, default_name: str) -> SceneSpec:
    def fail(field: str, message: str) -> SpecError:
        return SpecError(f"{origin}: {field}: {message}")

    if not isinstance(data, dict):
        raise fail("<top level>", f"expected a JSON object, got {type(data).__name__}")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise fail(sorted(unknown)[0], f"unknown field (allowed: {', '.join(sorted(_TOP_KEYS))})")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise fail("name", "must be a non-empty string")

    room_data = data.get("room", {})
    if not isinstance(room_data, dict):
        raise fail("room", "must be an object")
    unknown = set(room_data) - {"size", "wall_height"}
    if unknown:
        raise fail(f"room.{sorted(unknown)[0]}", "unknown field (allowed: size, wall_height)")
    size = _number_list(room_data.get("size", [4.0, 4.0]), 2, fail, "room.size", positive=True)
    wall_height = _number(room_data.get("wall_height", 2.6), fail, "room.wall_height", positive=True)
    room = RoomSpec(size=(size[0], size[1]), wall_height=wall_height)

    objects_data = data.get("objects")
    if not isinstance(objects_data, list) or not objects_data:
        raise fail("objects", "must be a non-empty list")
    objects: list[ObjectSpec] = []
    names: set[str] = set()
    per_category: dict[str, int] = {}
    for index, entry in enumerate(objects_data):
        field = f"objects[{index}]"
        if not isinstance(entry, dict):
            raise fail(field, "must be an object")
        unknown = set(entry) - _OBJECT_KEYS
        if unknown:
            raise fail(f"{field}.{sorted(unknown)[0]}", f"unknown field (allowed: {', '.join(sorted(_OBJECT_KEYS))})")
        mesh = texture = None
        if "mesh" in entry:
            mesh = _existing_file(entry["mesh"], base_dir, fail, f"{field}.mesh", MESH_SUFFIXES)
            if "texture" in entry:
                texture = _existing_file(entry["texture"], base_dir, fail, f"{field}.texture", (".png", ".jpg", ".jpeg"))
            category = entry.get("category", "user")
            if category not in assets.CATEGORY_CLASS_IDS or category in assets.BACKGROUND_CATEGORIES:
                objects_known = sorted(set(assets.CATEGORY_CLASS_IDS) - set(assets.BACKGROUND_CATEGORIES))
                raise fail(f"{field}.category", f"unknown object category {category!r} (known: {', '.join(objects_known)})")
        else:
            if "texture" in entry:
                raise fail(f"{field}.texture", "only allowed together with 'mesh'")
            if "category" not in entry:
                raise fail(field, "needs 'category' or 'mesh'")
            category = entry["category"]
            if category not in assets.CATEGORIES:
                raise fail(f"{field}.category", f"unknown category {category!r} (known: {', '.join(sorted(assets.CATEGORIES))})")
        scale = _number(entry.get("scale", 1.0), fail, f"{field}.scale", positive=True)
        if "scale" in entry and mesh is None:
            raise fail(f"{field}.scale", "only allowed together with 'mesh'")
        count = entry.get("count", 1)
        if not isinstance(count, int) or isinstance(count, bool) or count < 1:
            raise fail(f"{field}.count", f"must be a positive integer, got {count!r}")
        on = entry.get("on", "floor")
        if not isinstance(on, str):
            raise fail(f"{field}.on", "must be 'floor' or an object name")
        if on != "floor" and on not in names:
            raise fail(f"{field}.on", f"unknown support {on!r}: name 'floor' or an object defined earlier "
                                      f"(known: {', '.join(sorted(names)) or 'none'})")
        position = None
        if "position" in entry:
            raw = entry["position"]
            length = len(raw) if isinstance(raw, list) else 0
            if length not in (2, 3):
                raise fail(f"{field}.position", "must be [x, y] (support frame) or [x, y, z] (world)")
            position = tuple(_number_list(raw, length, fail, f"{field}.position"))
            if length == 3 and "on" in entry:
                raise fail(f"{field}.position", "an [x, y, z] world position cannot be combined with 'on'")
            if count > 1:
                raise fail(f"{field}.position", "cannot be combined with count > 1")
        region = None
        if "region" in entry:
            raw = entry["region"]
            if not (isinstance(raw, list) and len(raw) == 2):
                raise fail(f"{field}.region", "must be [[xmin, ymin], [xmax, ymax]]")
            lo = _number_list(raw[0], 2, fail, f"{field}.region[0]")
            hi = _number_list(raw[1], 2, fail, f"{field}.region[1]")
            if not (lo[0] < hi[0] and lo[1] < hi[1]):
                raise fail(f"{field}.region", f"min {lo} must be below max {hi}")
            region = ((lo[0], lo[1]), (hi[0], hi[1]))
        yaw = entry.get("yaw_deg", "random")
        if yaw == "random":
            yaw = None
        else:
            yaw = _number(yaw, fail, f"{field}.yaw_deg")
        tilt = None
        rotations = [key for key in ("yaw_deg", "rpy_deg", "quaternion") if key in entry]
        if len(rotations) > 1:
            raise fail(f"{field}.{rotations[1]}", f"give one of yaw_deg, rpy_deg, quaternion (got {rotations})")
        if "rpy_deg" in entry:
            roll, pitch, yaw_rpy = _number_list(entry["rpy_deg"], 3, fail, f"{field}.rpy_deg")
            yaw, tilt = split_yaw(rotation_from_rpy(roll, pitch, yaw_rpy))
        elif "quaternion" in entry:
            quaternion = _number_list(entry["quaternion"], 4, fail, f"{field}.quaternion")
            if not math.isclose(math.sqrt(sum(q * q for q in quaternion)), 1.0, abs_tol=1e-6):
                raise fail(f"{field}.quaternion", f"must be a unit quaternion [w, x, y, z], got {quaternion}")
            yaw, tilt = split_yaw(rotation_from_quaternion(*quaternion))
        base_name = entry.get("name")
        if base_name is not None and (not isinstance(base_name, str) or not base_name or base_name == "floor"):
            raise fail(f"{field}.name", "must be a non-empty string other than 'floor'")
        for _ in range(count):
            if base_name is not None and count == 1:
                object_name = base_name
            else:
                stem = base_name or category
                per_category[stem] = per_category.get(stem, 0) + 1
                object_name = f"{stem}_{per_category[stem]}"
                while object_name in names:
                    per_category[stem] += 1
                    object_name = f"{stem}_{per_category[stem]}"
            if object_name in names:
                raise fail(f"{field}.name", f"duplicate object name {object_name!r}")
            names.add(object_name)
            objects.append(ObjectSpec(name=object_name, category=category, mesh=mesh, texture=texture, scale=scale,
                                      on=on, position=position, region=region, yaw_deg=yaw, tilt=tilt))

    rearrange_data = data.get("rearrange", {})
    if not isinstance(rearrange_data, dict):
        raise fail("rearrange", "must be an object")
    unknown = set(rearrange_data) - {"move", "count"}
    if unknown:
        raise fail(f"rearrange.{sorted(unknown)[0]}", "unknown field (allowed: move, count)")
    move = rearrange_data.get("move", [])
    if not isinstance(move, list) or not all(isinstance(m, str) for m in move):
        raise fail("rearrange.move", "must be a list of object names")
    for position_in_list, moved in enumerate(move):
        if moved not in names:
            raise fail(f"rearrange.move[{position_in_list}]", f"unknown object {moved!r}")
    supports = {obj.on for obj in objects}
    for position_in_list, moved in enumerate(move):
        if moved in supports:
            raise fail(f"rearrange.move[{position_in_list}]", f"{moved!r} supports other objects and cannot move")
    move_count = rearrange_data.get("count", 0)
    if not isinstance(move_count, int) or isinstance(move_count, bool) or move_count < 0:
        raise fail("rearrange.count", "must be a non-negative integer")
    if move_count and move_count < len(move):
        raise fail("rearrange.count", f"{move_count} is fewer than the {len(move)} objects named in rearrange.move")
    return SceneSpec(name=name, source=origin, room=room, objects=tuple(objects),
                     rearrange=RearrangeSpec(move=tuple(move), count=move_count))


def rotation_from_rpy(roll_deg: float, pitch_deg: float, yaw_deg: float) -> list[list[float]]:
    """R = Rz(yaw) Ry(pitch) Rx(roll), degrees, as nested lists."""
    r, p, y = (math.radians(a) for a in (roll_deg, pitch_deg, yaw_deg))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr]]


def rotation_from_quaternion(w: float, x: float, y: float, z: float) -> list[list[float]]:
    """The rotation of the unit quaternion w + xi + yj + zk."""
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]


def split_yaw(rotation: list[list[float]]) -> tuple[float, tuple[tuple[float, float, float], ...]]:
    """(yaw degrees, tilt) with rotation = Rz(yaw) tilt: the layout turns objects about z, the tilt is
    applied to the mesh. tilt is Ry(pitch) Rx(roll) of the rotation's ZYX angles."""
    yaw = math.atan2(rotation[1][0], rotation[0][0])
    c, s = math.cos(-yaw), math.sin(-yaw)
    undo = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    tilt = tuple(tuple(sum(undo[i][k] * rotation[k][j] for k in range(3)) for j in range(3)) for i in range(3))
    return math.degrees(yaw), tilt


def _number(value: Any, fail, field: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise fail(field, f"must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise fail(field, f"must be > 0, got {value!r}")
    return float(value)


def _number_list(value: Any, length: int, fail, field: str, positive: bool = False) -> list[float]:
    if not isinstance(value, list) or len(value) != length:
        raise fail(field, f"must be a list of {length} numbers, got {value!r}")
    return [_number(v, fail, f"{field}[{i}]", positive) for i, v in enumerate(value)]


def _existing_file(value: Any, base_dir: Path, fail, field: str, suffixes: tuple[str, ...]) -> Path:
    if not isinstance(value, str) or not value:
        raise fail(field, "must be a file path")
    path = Path(value)
    if not path.is_absolute():
        path = (base_dir / path).resolve()
    if path.suffix.lower() not in suffixes:
        raise fail(field, f"{value!r} has an unsupported type (use {', '.join(suffixes)})")
    if not path.is_file():
        raise fail(field, f"file {str(path)!r} not found")
    return path
