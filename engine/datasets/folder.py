"""The "folder" layout: the simplest way to bring your own RGB-D video with instance masks.

    <sequence>/rgb/<name>.png|.jpg     8-bit colour
    <sequence>/depth/<name>.png        uint16, value = metres x depth_scale (0 = no depth)
    <sequence>/masks/<name>.png        uint8/uint16 instance ids from any segmenter, 0 = background
    <sequence>/poses.txt               one line per frame, in frame order: a row-major 4x4 T_wc
                                       (16 numbers), or TUM's 'timestamp tx ty tz qx qy qz qw'
    <sequence>/intrinsics.json         {"fx", "fy", "cx", "cy", "width", "height", "depth_scale"}
    <sequence>/instances.json          optional: class name of each instance id (instance_names.py)

Frames are the files of rgb/, in natural order of their names (frame_2 before frame_10;
timestamps and zero-padded numbers sort as numbers); depth/ and masks/ hold one file of the
same name (extension .png) per frame and nothing else. Poses are camera-to-world, OpenCV axes
(x right, y down, z forward), metres; '#' lines in poses.txt are comments. Pixel (u, v) looks along
((u - cx)/fx, (v - cy)/fy, 1): pixel centres at integers, as OpenCV's calibration gives them.
`depth_scale` must be declared (1000 for millimetres, 5000 for TUM-style, ...).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from engine.datasets.errors import DatasetError
from engine.datasets.instance_names import InstanceNames
from engine.datasets.intrinsics_spec import IntrinsicsSpec, parse_intrinsics, read_intrinsics_json
from engine.datasets.mask_files import MaskFileSequence
from engine.datasets.poses import read_text_file, read_trajectory, read_tum_trajectory

RGB, DEPTH, MASKS = "rgb", "depth", "masks"
POSES = "poses.txt"
INTRINSICS = "intrinsics.json"
RGB_SUFFIXES = (".png", ".jpg", ".jpeg")


def is_folder_layout(path: Path) -> bool:
    """True for a folder with rgb/, masks/ and poses.txt (the marks of this layout)."""
    return (path / RGB).is_dir() and (path / MASKS).is_dir() and (path / POSES).is_file()


def _natural_key(name: str) -> list:
    return [float(part) if part[0].isdigit() else part for part in re.findall(r"\d+(?:\.\d+)?|\D+", name)]


def frame_names(path: Path) -> list[str]:
    """Stems of the colour images, in natural order; DatasetError for duplicates or an empty rgb/."""
    folder = path / RGB
    if not folder.is_dir():
        raise DatasetError(folder, None, "folder not found (expected the colour images in it)")
    stems: dict[str, Path] = {}
    for entry in folder.iterdir():
        if entry.name.startswith(".") or entry.suffix.lower() not in RGB_SUFFIXES:
            continue
        if entry.stem in stems:
            raise DatasetError(entry, None, f"two colour images for frame {entry.stem!r}: {stems[entry.stem].name} "
                                            f"and {entry.name}")
        stems[entry.stem] = entry
    if not stems:
        raise DatasetError(folder, None, f"no colour images ({', '.join(RGB_SUFFIXES)}) found")
    return sorted(stems, key=_natural_key)


def _check_same_names(path: Path, folder: str, names: list[str]) -> None:
    """folder/ must hold exactly <name>.png for every frame name."""
    directory = path / folder
    if not directory.is_dir():
        raise DatasetError(directory, None, f"folder not found (expected one <name>.png per colour image)")
    present = {entry.stem: entry for entry in directory.iterdir() if not entry.name.startswith(".")}
    for position, name in enumerate(names):
        expected = directory / f"{name}.png"
        if not expected.is_file():
            raise DatasetError(expected, position, f"file not found: frame {position} has {RGB}/{name}.* but no "
                                                   f"{folder}/{name}.png")
    extra = sorted(set(present) - set(names))
    if extra:
        raise DatasetError(present[extra[0]], None, f"{folder}/ holds {len(extra)} file(s) without a colour image "
                                                    f"of the same name in {RGB}/ (first: {present[extra[0]].name})")


def read_pose_rows(path: Path, count: int) -> np.ndarray:
    """poses.txt in either form (told by the first line's count of numbers), one line per frame ->
    T_wc [count, 4, 4]."""
    first = next((line.split() for line in read_text_file(path, None).splitlines()
                  if line.strip() and not line.lstrip().startswith("#")), [])
    if len(first) == 8:
        _, poses, _ = read_tum_trajectory(path)
    else:
        poses = read_trajectory(path, comments=True)
    if len(poses) != count:
        raise DatasetError(path, min(len(poses), count), f"{len(poses)} pose lines for {count} frames (rgb/); "
                                                         "poses.txt needs exactly one line per frame, in frame order")
    return poses


class FolderSequence(MaskFileSequence):
    """A sequence in the "folder" layout (see the module docstring)."""

    layout = "folder"

    def __init__(self, path: str | os.PathLike, *, intrinsics: IntrinsicsSpec | None = None,
                 depth_scale: float | None = None, background_classes: set[int] | None = None):
        path = Path(path)
        if not path.is_dir():
            raise DatasetError(path, None, "sequence folder not found")
        if intrinsics is not None:
            camera, file_scale = parse_intrinsics(intrinsics, path)
        else:
            camera, file_scale = read_intrinsics_json(path / INTRINSICS)
        depth_scale = depth_scale if depth_scale is not None else file_scale
        if depth_scale is None:
            source = path / INTRINSICS if intrinsics is None else \
                Path(intrinsics) if isinstance(intrinsics, (str, os.PathLike)) else path
            raise DatasetError(source, None, "field 'depth_scale' missing: declare the depth PNG value per metre "
                                             "(1000 for millimetres, 5000 as TUM)")
        self.names = frame_names(path)
        """Frame name (file stem) of each frame."""
        for folder in (DEPTH, MASKS):
            _check_same_names(path, folder, self.names)
        rgb_files = {entry.stem: entry for entry in (path / RGB).iterdir() if entry.suffix.lower() in RGB_SUFFIXES}
        self._files = [{"rgb": rgb_files[name], "depth": path / DEPTH / f"{name}.png",
                        "mask": path / MASKS / f"{name}.png"} for name in self.names]
        poses = read_pose_rows(path / POSES, len(self.names))
        self._instance_names = InstanceNames.find(path)
        super().__init__(path=path, intrinsics=camera, poses=poses, frame_ids=list(range(len(self.names))),
                         depth_scale=depth_scale,
                         class_names=self._instance_names.class_names if self._instance_names else None,
                         background_classes=background_classes)
