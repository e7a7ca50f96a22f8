"""Dataset readers: every supported layout read into one `Frame` type through `open_sequence`.

    from engine.datasets import open_sequence
    sequence = open_sequence("data/room/seq0")        # layout detected
    for frame in sequence: ...                         # Frame: rgb, depth, instance, semantic, T_wc

Malformed input of any kind raises `DatasetError` (a ValueError) naming the file and frame.
"""
from engine.datasets.errors import DatasetError
from engine.datasets.frame import Frame
from engine.datasets.intrinsics_spec import INTRINSICS_FILES, parse_intrinsics, read_intrinsics_json
from engine.datasets.layouts import LAYOUTS, detect_layout, open_sequence
from engine.datasets.replica import ReplicaSequence
from engine.datasets.scannet import ScanNetSequence
from engine.datasets.scene_json import SceneMetadata, read_scene_json
from engine.datasets.sequence import ObjectInfo, Sequence

__all__ = ["DatasetError", "Frame", "Sequence", "ObjectInfo", "SceneMetadata", "ReplicaSequence", "ScanNetSequence",
           "LAYOUTS", "INTRINSICS_FILES", "detect_layout", "open_sequence", "parse_intrinsics",
           "read_intrinsics_json", "read_scene_json"]
