"""TUM RGB-D sequences (vision.in.tum.de/data/datasets/rgbd-dataset) with instance masks beside them.

    <sequence>/rgb.txt              '# comments', then 'timestamp rgb/<timestamp>.png' per line
    <sequence>/depth.txt            'timestamp depth/<timestamp>.png' per line
    <sequence>/groundtruth.txt      'timestamp tx ty tz qx qy qz qw' per line (T_wc of the colour camera)
    <sequence>/rgb/, depth/         8-bit colour, uint16 depth (value = metres x 5000)
    <sequence>/masks/<stem>.png     instance ids of the colour image rgb/<stem>.png (uint8/uint16, 0 = background)
    <sequence>/instances.json       optional: class name of each instance id (instance_names.py)
    <sequence>/intrinsics.json      optional: intrinsics (and depth_scale) overriding the Freiburg defaults

A frame is an rgb.txt entry that has a depth.txt entry within `max_difference` seconds (greedy
closest-first pairing, as TUM's associate.py does, default 0.02 s) and a ground-truth pose: the
groundtruth.txt rows just before and after its timestamp, at most `max_pose_gap` seconds apart,
interpolated (linear translation, spherical rotation) at the colour timestamp. Entries without a
depth partner or a pose are left out, as associate.py leaves them, and listed in `unmatched`;
frames are numbered 0..N-1 in time order. The mask of a frame is named after its colour image
(rgb/1305031102.175304.png -> masks/1305031102.175304.png), so it survives any re-association.

Intrinsics: `intrinsics=` if given, else intrinsics.json / cam_params.json in the folder, else
the published Freiburg 1/2/3 calibration chosen by the folder name (rgbd_dataset_freiburg1_xyz,
fr2_desk, ...). Lens distortion (fr1, fr2) is ignored, as most RGB-D mappers do.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from kernels.common.camera import Intrinsics
from engine.datasets.errors import DatasetError
from engine.datasets.instance_names import InstanceNames
from engine.datasets.intrinsics_spec import INTRINSICS_FILES, IntrinsicsSpec, find_intrinsics, parse_intrinsics
from engine.datasets.mask_files import MaskFileSequence
from engine.datasets.poses import parse_numbers, read_text_file, read_tum_trajectory

RGB_LIST = "rgb.txt"
DEPTH_LIST = "depth.txt"
GROUNDTRUTH = "groundtruth.txt"
MASKS = "masks"

TUM_DEPTH_SCALE = 5000.0
"""TUM's depth factor: PNG value 5000 = 1 m."""
FREIBURG_INTRINSICS = {
    1: Intrinsics(fx=517.3, fy=516.5, cx=318.6, cy=255.3, width=640, height=480),
    2: Intrinsics(fx=520.9, fy=521.0, cx=325.1, cy=249.7, width=640, height=480),
    3: Intrinsics(fx=535.4, fy=539.2, cx=320.1, cy=247.6, width=640, height=480),
}
"""The published colour-camera calibration of the three Kinects (TUM RGB-D "File Formats",
intrinsic camera calibration); depth images are registered to the colour camera."""
_FREIBURG_NAME = re.compile(r"(?:freiburg|fr)([123])(?![0-9])", re.IGNORECASE)


def is_tum(path: Path) -> bool:
    """True for a folder holding TUM's rgb.txt and depth.txt."""
    return (path / RGB_LIST).is_file() and (path / DEPTH_LIST).is_file()


def freiburg_intrinsics(path: Path) -> Intrinsics:
    """The Freiburg camera named in the folder name (freiburg1 / fr1, ...)."""
    match = _FREIBURG_NAME.search(Path(path).resolve().name)
    if match is None:
        raise DatasetError(path, None, "cannot tell the camera: the folder name names no Freiburg sensor "
                                       "(freiburg1/2/3 or fr1/2/3, as in rgbd_dataset_freiburg1_xyz); pass "
                                       f"intrinsics= / --intrinsics or put {INTRINSICS_FILES[0]} in the folder")
    return FREIBURG_INTRINSICS[int(match.group(1))]


def read_file_list(path: Path) -> list[tuple[float, str, int]]:
    """A TUM rgb.txt / depth.txt: (timestamp, file name, line number) per entry, in file order.

    Timestamps must increase strictly (the errors name the line); '#' lines are comments.
    """
    entries: list[tuple[float, str, int]] = []
    for line_number, line in enumerate(read_text_file(path, None).splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.split()
        if len(parts) != 2:
            raise DatasetError(path, None, f"line {line_number}: expected 'timestamp filename', got {text!r}")
        timestamp = parse_numbers(path, None, parts[0], f"line {line_number} timestamp")[0]
        if not np.isfinite(timestamp):
            raise DatasetError(path, None, f"line {line_number}: timestamp {parts[0]!r} is not finite")
        if entries and not timestamp > entries[-1][0]:
            raise DatasetError(path, None, f"line {line_number}: timestamp {parts[0]} does not increase "
                                           f"(line {entries[-1][2]}: {entries[-1][0]!r})")
        entries.append((timestamp, parts[1], line_number))
    if not entries:
        raise DatasetError(path, None, "lists no files")
    return entries


def associate(first: np.ndarray, second: np.ndarray, max_difference: float) -> list[tuple[int, int]]:
    """TUM associate.py's pairing of two sorted timestamp arrays: candidate pairs closer than
    `max_difference`, taken closest first, each timestamp used once; (i, j) index pairs sorted by i.

    Only the pairs inside the window are formed (searchsorted), so this is O(N log N), not
    associate.py's O(N M), with the same result.
    """
    first, second = np.asarray(first, np.float64), np.asarray(second, np.float64)
    lower = np.searchsorted(second, first - max_difference, side="left")
    upper = np.searchsorted(second, first + max_difference, side="right")
    candidates = [(abs(first[i] - second[j]), i, j) for i in range(len(first)) for j in range(lower[i], upper[i])
                  if abs(first[i] - second[j]) < max_difference]
    candidates.sort()
    used_first, used_second, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_first and j not in used_second:
            used_first.add(i)
            used_second.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def interpolate_poses(times: np.ndarray, poses: np.ndarray, queries: np.ndarray,
                      max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses at `queries` from a trajectory sampled at increasing `times`: (T_wc [Q, 4, 4], found [Q]).

    A query is found when it lies between two samples at most `max_gap` apart (or on a sample);
    translation is interpolated linearly, rotation spherically (scipy Slerp).
    """
    from scipy.spatial.transform import Rotation, Slerp

    queries = np.asarray(queries, np.float64)
    out = np.tile(np.eye(4), (len(queries), 1, 1))
    after = np.searchsorted(times, queries, side="left")
    exact = (after < len(times)) & (times[np.minimum(after, len(times) - 1)] == queries)
    inside = (after > 0) & (after < len(times))
    before = np.maximum(after - 1, 0)
    after_clipped = np.minimum(after, len(times) - 1)
    # 1 us slack: a Unix timestamp (~1.3e9 s) in float64 is rounded to ~2e-7 s
    gap_ok = (times[after_clipped] - times[before]) <= max_gap + 1e-6
    found = exact | (inside & gap_ok)
    if len(times) >= 2 and found.any():
        slerp = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))
        query = np.clip(queries[found], times[0], times[-1])
        out[found, :3, :3] = slerp(query).as_matrix()
        for axis in range(3):
            out[found, axis, 3] = np.interp(query, times, poses[:, axis, 3])
    elif found.any():  # a one-row trajectory: only exact hits
        out[found] = poses[0]
    return out, found


class TUMSequence(MaskFileSequence):
    """A TUM RGB-D sequence with instance masks (see the module docstring)."""

    layout = "tum"

    def __init__(self, path: str | os.PathLike, *, intrinsics: IntrinsicsSpec | None = None,
                 depth_scale: float | None = None, max_difference: float = 0.02, max_pose_gap: float = 0.1,
                 background_classes: set[int] | None = None):
        path = Path(path)
        if not path.is_dir():
            raise DatasetError(path, None, "sequence folder not found")
        for name, value in (("max_difference", max_difference), ("max_pose_gap", max_pose_gap)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise DatasetError(path, None, f"{name} must be a positive number of seconds, got {value!r}")
        if intrinsics is not None:
            camera, file_scale = parse_intrinsics(intrinsics, path)
        elif any((path / name).is_file() for name in INTRINSICS_FILES):
            camera, file_scale = find_intrinsics(path)
        else:
            camera, file_scale = freiburg_intrinsics(path), None
        depth_scale = next(s for s in (depth_scale, file_scale, TUM_DEPTH_SCALE) if s is not None)

        rgb = read_file_list(path / RGB_LIST)
        depth = read_file_list(path / DEPTH_LIST)
        pose_times, poses, _ = read_tum_trajectory(path / GROUNDTRUTH)
        if len(pose_times) == 0:
            raise DatasetError(path / GROUNDTRUTH, None, "holds no pose row")
        rgb_times = np.array([entry[0] for entry in rgb])
        pairs = associate(rgb_times, np.array([entry[0] for entry in depth]), max_difference)
        paired = dict(pairs)
        frame_poses, has_pose = interpolate_poses(pose_times, poses, rgb_times, max_pose_gap)
        self.unmatched: list[tuple[str, str]] = []
        """(rgb.txt entry, why it was left out) of every colour frame that is not a frame."""
        kept = []
        for i, (timestamp, name, line) in enumerate(rgb):
            if i not in paired:
                self.unmatched.append((name, f"no depth.txt entry within {max_difference:g} s"))
            elif not has_pose[i]:
                self.unmatched.append((name, f"no groundtruth.txt rows around {timestamp:.6f} at most "
                                             f"{max_pose_gap:g} s apart"))
            else:
                kept.append(i)
        if not kept:
            raise DatasetError(path / RGB_LIST, None, f"no frame: none of its {len(rgb)} entries has both a depth "
                                                      f"image within {max_difference:g} s and a ground-truth pose "
                                                      f"(first reason: {self.unmatched[0][1]})")
        self.timestamps = rgb_times[kept]
        """Colour timestamp of each frame, seconds."""
        self._files = []
        for position, i in enumerate(kept):
            rgb_file = path / rgb[i][1]
            files = {"rgb": rgb_file, "depth": path / depth[paired[i]][1],
                     "mask": path / MASKS / f"{rgb_file.stem}.png"}
            for key, file in files.items():
                if not file.is_file():
                    listed = {"rgb": f"{RGB_LIST} line {rgb[i][2]}", "depth": f"{DEPTH_LIST} line "
                              f"{depth[paired[i]][2]}", "mask": f"the mask of {rgb[i][1]}"}[key]
                    raise DatasetError(file, position, f"file not found ({listed})")
            self._files.append(files)
        self._instance_names = InstanceNames.find(path)
        fps = float((len(kept) - 1) / (self.timestamps[-1] - self.timestamps[0])) if len(kept) > 1 else None
        super().__init__(path=path, intrinsics=camera, poses=frame_poses[kept], frame_ids=list(range(len(kept))),
                         depth_scale=depth_scale,
                         class_names=self._instance_names.class_names if self._instance_names else None,
                         background_classes=background_classes, fps=fps)
