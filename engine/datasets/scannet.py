"""ScanNet sequences as exported by SensReader (python/reader.py) plus the 2D label zips.

    <scan>/color/<i>.jpg                 8-bit colour, usually 1296x968
    <scan>/depth/<i>.png                 uint16 millimetres (depth shift 1000), usually 640x480
    <scan>/pose/<i>.txt                  4x4 camera-to-world; all -inf where tracking was lost
    <scan>/intrinsic/intrinsic_depth.txt 4x4, K in the top-left 3x3
    <scan>/intrinsic/intrinsic_color.txt 4x4
    <scan>/instance-filt/<i>.png         8-bit instance ids, 0 = unannotated (background)
    <scan>/label-filt/<i>.png            16-bit ScanNet label ids (optional)

Frames come at the depth camera's resolution and intrinsics: colour is resampled into the depth
camera (bilinear), label images at colour resolution with nearest. Colour and depth cameras are
assumed to share centre and orientation (SensReader exports are registered this way), so the
resampling is the per-axis map given by the two intrinsic matrices, not a plain resize. Pixel
centres are taken at integer coordinates.

i may run in steps (reader.py --frame_skip); every folder must hold the same frames. A pose
that is not finite raises unless `skip_invalid_poses=True`, which drops those frames (then
`Frame.index` keeps the on-disk number and `len()` counts the kept frames).
"""
from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

from engine.datasets.errors import DatasetError
from engine.datasets.images import image_size, label_to_int, read_depth, read_image, rgb_to_float
from engine.datasets.numbering import check_same_frames, check_strided, numbered_files
from engine.datasets.poses import check_pose, read_matrix
from engine.datasets.sequence import Sequence
from kernels.common.camera import Intrinsics, resample_to_intrinsics

COLOR = ("color", "", ".jpg")
DEPTH = ("depth", "", ".png")
POSE = ("pose", "", ".txt")
INSTANCE = ("instance-filt", "", ".png")
SEMANTIC = ("label-filt", "", ".png")
INTRINSIC_DEPTH = Path("intrinsic") / "intrinsic_depth.txt"
INTRINSIC_COLOR = Path("intrinsic") / "intrinsic_color.txt"
LABELS_TSV = "scannetv2-labels.combined.tsv"

SCANNET_DEPTH_SCALE = 1000.0
"""SensReader's depth shift: depth PNGs in millimetres."""
SCANNET_BACKGROUND_CLASSES = frozenset({0, 1, 3, 16, 21, 41, 128, 161, 232})
"""ScanNet label ids vMAP's dataset.py treats as background (unannotated, wall, floor, window,
curtain/pillar, ceiling, shower walls, doorframe, light switch)."""


def _read_class_names(sequence_path: Path) -> dict[int, str]:
    """ScanNet label id -> category from scannetv2-labels.combined.tsv in the scan folder or above."""
    for folder in (sequence_path, sequence_path.parent, sequence_path.parent.parent):
        tsv = folder / LABELS_TSV
        if not tsv.is_file():
            continue
        try:
            with tsv.open(newline="") as handle:
                rows = list(csv.DictReader(handle, delimiter="\t"))
            return {int(row["id"]): row["category"] for row in rows}
        except (OSError, KeyError, ValueError, TypeError) as error:
            raise DatasetError(tsv, None, f"cannot read label table (need 'id' and 'category' columns): "
                                          f"{type(error).__name__}: {error}") from error
    return {}


class ScanNetSequence(Sequence):
    """A SensReader-exported ScanNet scan (see module docstring for layout and conventions)."""

    layout = "scannet"

    def __init__(self, path: str | os.PathLike, *, skip_invalid_poses: bool = False,
                 depth_scale: float | None = None, background_classes: set[int] | None = None):
        path = Path(path)
        if not path.is_dir():
            raise DatasetError(path, None, "sequence folder not found")
        folders = {"color": COLOR, "depth": DEPTH, "pose": POSE, "instance": INSTANCE}
        if (path / SEMANTIC[0]).is_dir():
            folders["semantic"] = SEMANTIC
        self._files = {key: numbered_files(path / name, prefix, suffix)
                       for key, (name, prefix, suffix) in folders.items()}
        frames = check_same_frames({f"{name}/": check_strided(self._files[key], path / name, prefix, suffix)
                                    for key, (name, prefix, suffix) in folders.items()}, path)

        kept, poses = [], []
        for frame in frames:
            pose_file = self._files["pose"][frame]
            pose = read_matrix(pose_file, frame)
            if not np.all(np.isfinite(pose)):
                if skip_invalid_poses:
                    continue
                raise DatasetError(pose_file, frame, "pose is not finite (ScanNet marks frames where tracking "
                                                     "was lost with -inf); pass skip_invalid_poses=True to drop them")
            poses.append(check_pose(pose_file, frame, pose))
            kept.append(frame)
        if not kept:
            raise DatasetError(path / POSE[0], None, "every pose is invalid; no frame left")

        first = kept[0]
        depth_height, depth_width = image_size(self._files["depth"][first], first)
        depth_K = read_matrix(path / INTRINSIC_DEPTH, None, ((4, 4), (3, 3)))
        color_height, color_width = image_size(self._files["color"][first], first)
        color_K = read_matrix(path / INTRINSIC_COLOR, None, ((4, 4), (3, 3)))
        try:
            camera = Intrinsics.from_matrix(depth_K, depth_width, depth_height)
            self._color_intrinsics = Intrinsics.from_matrix(color_K, color_width, color_height)
        except ValueError as error:
            raise DatasetError(path / "intrinsic", None, str(error)) from error
        super().__init__(path=path, intrinsics=camera, poses=np.array(poses), frame_ids=kept,
                         depth_scale=SCANNET_DEPTH_SCALE if depth_scale is None else depth_scale,
                         class_names=_read_class_names(path),
                         background_classes=set(SCANNET_BACKGROUND_CLASSES if background_classes is None
                                                else background_classes))

    @property
    def color_intrinsics(self) -> Intrinsics:
        """Intrinsics of the original colour images (before resampling into the depth camera)."""
        return self._color_intrinsics

    def _label_files(self, frame_id: int) -> tuple[Path, Path]:
        return self._files["instance"][frame_id], self._files["semantic"][frame_id]

    def _to_depth_camera(self, path: Path, frame_id: int, pixels: np.ndarray, what: str, nearest: bool) -> np.ndarray:
        size = pixels.shape[:2]
        if size == self.intrinsics.shape:
            return pixels
        if size != self._color_intrinsics.shape:
            raise DatasetError(path, frame_id, f"{what} image is {size[1]}x{size[0]} (WxH); expected the depth "
                                               f"size {self.intrinsics.width}x{self.intrinsics.height} or the colour "
                                               f"size {self._color_intrinsics.width}x{self._color_intrinsics.height}")
        return resample_to_intrinsics(pixels, self._color_intrinsics, self.intrinsics, nearest=nearest)

    def image_files(self, position: int):
        frame_id = self.frame_ids[position]
        files = [("colour", self._files["color"][frame_id], None),
                 ("depth", self._files["depth"][frame_id], self.intrinsics.shape)]
        return files + [(kind, self._files[key][frame_id], None) for key, kind in
                        (("instance", "instance"), ("semantic", "class")) if key in self._files]

    def _read_images(self, position: int, frame_id: int):
        depth = read_depth(self._files["depth"][frame_id], frame_id, self.depth_scale, self.intrinsics.shape)
        color_file = self._files["color"][frame_id]
        rgb = rgb_to_float(color_file, frame_id, read_image(color_file, frame_id))
        rgb = self._to_depth_camera(color_file, frame_id, rgb, "colour", nearest=False)
        labels = []
        for key, what in (("instance", "instance"), ("semantic", "class")):
            if key not in self._files:
                labels.append(None)
                continue
            label_file = self._files[key][frame_id]
            ids = label_to_int(label_file, frame_id, read_image(label_file, frame_id), what)
            labels.append(self._to_depth_camera(label_file, frame_id, ids, what, nearest=True))
        return rgb.astype(np.float32, copy=False), depth, labels[0], labels[1]
