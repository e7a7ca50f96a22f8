"""The `RunRecorder` interface the run loop talks to, and how a recorder is chosen from the flags."""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Protocol

import numpy as np
import trimesh

from kernels.common.camera import Intrinsics
from engine.viewer.objects import ObjectBox

VIEWERS = ("rerun",)
DEFAULT_RECORDING = "recording.rrd"
"""Recording written into the run folder when a viewer is asked for on a machine without a display."""


class ViewerError(RuntimeError):
    """A viewer or recording cannot be opened as asked (the message says why and what to do)."""


class RunRecorder(Protocol):
    """What the run loop calls; every method must be cheap next to a mapper step."""

    record_path: Path | None
    """The recording file being written, or None (live viewer only)."""

    def begin(self, name: str, intrinsics: Intrinsics, frames: int) -> None:
        """Once, before the first frame: the sequence's name, camera and number of frames to come."""

    def log_frame(self, frame, boxes: list[ObjectBox], step_row: dict | None, timings_ms: dict) -> None:
        """After each mapper step, on the frame's timeline (`frame.index`).

        frame: the `engine.datasets.Frame` just mapped; boxes: every object's box after the step;
        step_row: the frame's losses.jsonl row ({"losses": {id: [depth, colour, mask, total]},
        "created", "grew", "priors"}), None for methods without one; timings_ms: phase -> ms.
        """

    def log_meshes(self, frame_index: int, meshes: dict[int, trimesh.Trimesh | None]) -> None:
        """Intermediate object meshes (every --mesh-every frames), at `frame_index`."""

    def finish(self, run_dir: Path) -> None:
        """After the run folder is complete: final meshes, library entries and timings from its files."""

    def close(self) -> None:
        """Flush and close every sink (idempotent). A recording appears under its name only if
        `finish` ran: an interrupted run leaves NAME.partial.rrd, readable up to its last frame."""


def display_available() -> bool:
    """True where a native viewer window can open (always on macOS/Windows; X11/Wayland on Linux)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_run_recorder(viewer: str | None = None, record: str | os.PathLike | None = None, *,
                      out_dir: str | os.PathLike | None = None, viewer_url: str | None = None,
                      max_image_width: int = 320, log=print) -> RunRecorder | None:
    """The recorder the flags ask for, or None when both are off (the default: nothing is logged).

    viewer: 'rerun' streams to a rerun viewer: the one at `viewer_url` (e.g.
    rerun+http://127.0.0.1:9876/proxy) or else a newly spawned native viewer; on a machine without
    a display and no `record`, the recording is written to OUT_DIR/recording.rrd instead.
    record: write a .rrd recording there (no display needed; also with a viewer).
    max_image_width: images are decimated by a whole stride to at most this width (pixels).
    """
    if viewer is not None and viewer not in VIEWERS:
        raise ViewerError(f"--viewer must be one of {VIEWERS}, got {viewer!r}")
    if viewer_url is not None and viewer is None:
        raise ViewerError("--viewer-url needs --viewer rerun")
    if viewer is None and record is None:
        return None
    if isinstance(max_image_width, bool) or not isinstance(max_image_width, (int, np.integer)) or max_image_width < 1:
        raise ViewerError(f"max_image_width must be a positive number of pixels, got {max_image_width!r}")
    spawn = viewer is not None and viewer_url is None
    if spawn and not display_available():
        if record is None:
            if out_dir is None:
                raise ViewerError("--viewer rerun: no display here (DISPLAY is unset); pass --record RUN.rrd")
            record = Path(out_dir) / DEFAULT_RECORDING
        log(f"viewer: no display here; writing the recording to {record} instead "
            f"(open it with `rerun {record}` where there is one)")
        spawn = False
    try:
        from engine.viewer.rerun_recorder import RerunRecorder
    except ImportError as error:
        raise ViewerError(f"--viewer / --record need the rerun-sdk package ({error}); install it with "
                          "`pip install -e '.[viewer]'`") from None
    return RerunRecorder(record=None if record is None else Path(record), spawn=spawn, url=viewer_url,
                         max_image_width=int(max_image_width))
