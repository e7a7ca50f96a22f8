"""Intrinsics given by the user for layouts that do not carry them (vMAP Replica without scene.json).

Accepted forms of `intrinsics=` (and of a CLI flag's text):
- an `Intrinsics`;
- a mapping {fx, fy, cx, cy, width, height} (or w/h for width/height), optionally
  {"camera": {...}} around it as in vMAP's configs and Replica's cam_params.json;
- the path of a JSON file holding such a mapping; a vMAP config's trainer.scale (or a top-level
  depth_scale) is taken as the depth scale;
- the text "fx,fy,cx,cy,width,height".
Without `intrinsics=`, the sequence folder and its parent are searched for INTRINSICS_FILES.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping

from engine.datasets.errors import DatasetError
from kernels.common.camera import Intrinsics

INTRINSICS_FILES = ("intrinsics.json", "cam_params.json")
"""File names searched for in the sequence folder, then its parent (vMAP's Replica_empty keeps
cam_params.json one level up)."""

IntrinsicsSpec = Intrinsics | Mapping[str, Any] | str | os.PathLike


def _from_mapping(data: Mapping[str, Any], source: Path) -> tuple[Intrinsics, float | None]:
    camera = data.get("camera", data)
    if not isinstance(camera, Mapping):
        raise DatasetError(source, None, "field 'camera' must be an object")
    aliases = {"width": ("width", "w"), "height": ("height", "h"), "fx": ("fx",), "fy": ("fy",),
               "cx": ("cx",), "cy": ("cy",)}
    values = {}
    for field, names in aliases.items():
        found = [camera[name] for name in names if name in camera]
        if not found:
            raise DatasetError(source, None, f"intrinsics field '{field}' missing (need fx, fy, cx, cy, width, height)")
        values[field] = found[0]
    try:
        intrinsics = Intrinsics(**values)
    except ValueError as error:
        raise DatasetError(source, None, str(error)) from error
    trainer = data.get("trainer")
    depth_scale = data.get("depth_scale", trainer.get("scale") if isinstance(trainer, Mapping) else None)
    if depth_scale is not None and (isinstance(depth_scale, bool) or not isinstance(depth_scale, (int, float))
                                    or not depth_scale > 0):
        raise DatasetError(source, None, f"depth scale must be a positive number, got {depth_scale!r}")
    return intrinsics, None if depth_scale is None else float(depth_scale)


def read_intrinsics_json(path: Path) -> tuple[Intrinsics, float | None]:
    """(intrinsics, depth scale or None) from a JSON file in one of the accepted forms."""
    if not path.is_file():
        raise DatasetError(path, None, "intrinsics file not found")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DatasetError(path, None, f"cannot parse JSON ({type(error).__name__}: {error})") from error
    if not isinstance(data, dict):
        raise DatasetError(path, None, "intrinsics JSON must be an object")
    return _from_mapping(data, path)


def parse_intrinsics(spec: IntrinsicsSpec, sequence_path: Path) -> tuple[Intrinsics, float | None]:
    """(intrinsics, depth scale or None) from any accepted form of `intrinsics=`."""
    if isinstance(spec, Intrinsics):
        return spec, None
    if isinstance(spec, Mapping):
        return _from_mapping(spec, sequence_path)
    text = os.fspath(spec)
    if text.count(",") == 5 and not Path(text).exists():
        parts = text.split(",")
        try:
            fx, fy, cx, cy = (float(p) for p in parts[:4])
            width, height = (int(p) for p in parts[4:])
            return Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height), None
        except ValueError as error:
            raise DatasetError(sequence_path, None, f"intrinsics {text!r}: expected 'fx,fy,cx,cy,width,height' "
                                                    f"({error})") from error
    return read_intrinsics_json(Path(text))


def find_intrinsics(sequence_path: Path) -> tuple[Intrinsics, float | None]:
    """Intrinsics from the first INTRINSICS_FILES file in the sequence folder or its parent."""
    for folder in (sequence_path, sequence_path.parent):
        for name in INTRINSICS_FILES:
            if (folder / name).is_file():
                return read_intrinsics_json(folder / name)
    raise DatasetError(sequence_path, None,
                       "no intrinsics: this vMAP Replica sequence has no scene.json; pass intrinsics= (an "
                       "Intrinsics, 'fx,fy,cx,cy,width,height' or a JSON file such as a vMAP config) or put "
                       f"one of {', '.join(INTRINSICS_FILES)} beside it (vMAP's Replica renders use "
                       "600,600,599.5,339.5,1200,680)")
