"""Layout detection and `open_sequence`, the one entry point for reading a video."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from engine.datasets import folder, replica, scannet, tum
from engine.datasets.errors import DatasetError
from engine.datasets.intrinsics_spec import IntrinsicsSpec
from engine.datasets.sequence import Sequence

LAYOUTS = ("priormap", "replica", "scannet", "tum", "folder")
"""'priormap': vMAP Replica files + scene.json; 'replica': vMAP Replica files, intrinsics given
separately; 'scannet': SensReader export + instance-filt/label-filt; 'tum': TUM RGB-D + masks/
(tum.py); 'folder': rgb/, depth/, masks/, poses.txt, intrinsics.json (folder.py)."""


def detect_layout(path: str | os.PathLike) -> str:
    """The layout of a sequence folder, from the files that mark each one."""
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(path, None, "sequence folder not found")
    if (path / replica.SCENE_JSON).is_file():
        return "priormap"
    if (path / replica.RGB[0]).is_dir() and (path / replica.TRAJECTORY).is_file():
        return "replica"
    if (path / scannet.COLOR[0]).is_dir() and (path / scannet.POSE[0]).is_dir():
        return "scannet"
    if tum.is_tum(path):
        return "tum"
    if folder.is_folder_layout(path):
        return "folder"
    raise DatasetError(path, None, "unknown dataset layout: expected scene.json (priormap), rgb/ with "
                                   "traj_w_c.txt (vMAP Replica), color/ with pose/ (ScanNet export), rgb.txt with "
                                   "depth.txt (TUM RGB-D) or rgb/, masks/ with poses.txt (folder layout)")


def open_sequence(path: str | os.PathLike, layout: str = "auto", intrinsics: IntrinsicsSpec | None = None,
                  **options: Any) -> Sequence:
    """Open a sequence folder as a lazily read `Sequence`.

    layout: 'auto' (detect_layout) or one of LAYOUTS. intrinsics: only for 'replica' (see
    intrinsics_spec). options: depth_scale (replica, scannet: PNG value per metre, default 1000),
    background_classes (any layout: set of class ids), skip_invalid_poses (scannet: drop frames
    whose pose is not finite instead of raising).
    """
    if layout == "auto":
        layout = detect_layout(path)
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be 'auto' or one of {LAYOUTS}, got {layout!r}")
    allowed = {"priormap": {"background_classes"}, "replica": {"background_classes", "depth_scale"},
               "scannet": {"background_classes", "depth_scale", "skip_invalid_poses"},
               "tum": {"background_classes", "depth_scale", "max_difference", "max_pose_gap"},
               "folder": {"background_classes", "depth_scale"}}[layout]
    unknown = set(options) - allowed
    if unknown:
        raise TypeError(f"open_sequence(layout={layout!r}) does not take {sorted(unknown)}; it takes {sorted(allowed)}")
    if layout in ("tum", "folder"):
        reader = tum.TUMSequence if layout == "tum" else folder.FolderSequence
        return reader(path, intrinsics=intrinsics, **options)
    if layout == "scannet":
        if intrinsics is not None:
            raise TypeError("ScanNet sequences carry their intrinsics (intrinsic/); do not pass intrinsics=")
        return scannet.ScanNetSequence(path, **options)
    if layout == "priormap" and not (Path(path) / replica.SCENE_JSON).is_file():
        raise DatasetError(Path(path) / replica.SCENE_JSON, None, "file not found (layout 'priormap' needs it; "
                                                                  "use layout='replica' for plain vMAP data)")
    return replica.ReplicaSequence(path, intrinsics=intrinsics, scene_json=layout == "priormap", **options)
