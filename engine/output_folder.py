"""A run folder's identity, state and lock: what makes a folder safe to write a run into.

A folder is a priormap run folder when it holds `run.json`, the marker every run writes first
(format tag, status 'running' or 'finished', frames done) — or, for runs made before the marker,
a config.json with priormap's keys. Only such a folder is ever cleaned: a non-empty folder of any
other kind is refused, whatever the flags. An existing run is never replaced by accident: a fresh
run into it needs `overwrite` (a forgotten `--resume` is refused, naming both ways on).

One writer per run folder: the run holds `<run>/.lock` (engine.file_lock) from before it cleans
anything until its last output is written; a second run is refused at once with the holder's PID.
"""
from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import shutil
from pathlib import Path
from typing import Iterator

from engine import file_lock
from kernels.common.atomic_io import remove_partial_files, write_json

MARKER = "run.json"
MARKER_FORMAT = "priormap-run"
MARKER_VERSION = 1
LOCK_FILE = ".lock"
RUNNING, FINISHED = "running", "finished"
RUN_OUTPUTS = ("checkpoint.npz", "scene.ply", "background.ply", "timings.json", "losses.jsonl", "config.json",
               "priors.json", "objects.json", "scene.glb", "recording.rrd", MARKER)
"""Files of a run (what a fresh run into an old run folder removes, besides the folders below)."""
RUN_OUTPUT_FOLDERS = ("meshes", "eval", "plots")
_IGNORED = (LOCK_FILE, "recording.partial.rrd")
"""What a folder may hold and still count as empty: the lock, and the recording the run's own viewer
(engine.viewer, opened before the run) has just started."""


class RunError(RuntimeError):
    """A run cannot start or resume as asked (the message says why and what to do)."""


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def read_marker(run_dir: str | Path) -> dict | None:
    """The run.json of `run_dir`, or None when there is none (or it is not priormap's)."""
    path = Path(run_dir) / MARKER
    try:
        marker = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) and marker.get("format") == MARKER_FORMAT else None


def write_marker(run_dir: Path, status: str, frames_done: int, frames_total: int, method: str) -> None:
    write_json(run_dir / MARKER, {"format": MARKER_FORMAT, "version": MARKER_VERSION, "status": status,
                                  "frames_done": int(frames_done), "frames_total": int(frames_total),
                                  "method": method, "updated_utc": _utc_now()})


def _legacy_config(run_dir: Path) -> bool:
    try:
        config = json.loads((run_dir / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(config, dict) and {"method", "mapper", "dataset"} <= set(config)


def is_run_folder(run_dir: str | Path) -> bool:
    """Whether priormap wrote a run into `run_dir` (marker, or an older run's config.json)."""
    run_dir = Path(run_dir)
    return read_marker(run_dir) is not None or _legacy_config(run_dir)


def unfinished_reason(run_dir: str | Path) -> str | None:
    """Why `run_dir` holds no finished run (killed, still running), or None when it does.

    Runs without a marker (made before it existed, or written by hand) count as finished unless
    they hold a checkpoint but no timings.json (the last file an older run wrote)."""
    run_dir = Path(run_dir)
    marker = read_marker(run_dir)
    if marker is not None:
        if marker.get("status") == FINISHED:
            return None
        return (f"the run is unfinished ({marker.get('frames_done')} of {marker.get('frames_total')} frames; "
                f"killed or still running)")
    if (run_dir / "checkpoint.npz").exists() and not (run_dir / "timings.json").exists():
        return "the run is unfinished (a checkpoint but no timings.json)"
    return None


def _contents(folder: Path) -> list[str]:
    return sorted(entry.name for entry in folder.iterdir() if entry.name not in _IGNORED)


def check_target(out_dir: str | Path, *, resume: bool, overwrite: bool) -> None:
    """RunError unless a run may be written into `out_dir` as asked (nothing is changed here):
    `out_dir` is missing, empty, or a run folder; a run folder's run is replaced only with
    `overwrite`, continued only with `resume`."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise RunError(f"--out {out_dir}: exists and is not a folder")
    if not out_dir.exists():
        if resume:
            raise RunError(f"{out_dir}: nothing to resume (the folder does not exist)")
        return
    contents = _contents(out_dir)
    if not contents:
        if resume:
            raise RunError(f"{out_dir}: nothing to resume (the folder is empty)")
        return
    if not is_run_folder(out_dir):
        raise RunError(f"--out {out_dir}: not empty and not a priormap run folder (no {MARKER}; holds "
                       f"{', '.join(contents[:5])}{', ...' if len(contents) > 5 else ''}); refusing to write into "
                       f"it. Choose a new or empty folder")
    if resume or overwrite:
        return
    reason = unfinished_reason(out_dir)
    if reason is not None and (out_dir / "checkpoint.npz").exists():
        raise RunError(f"--out {out_dir}: holds a checkpoint of an earlier run ({reason}); continue it with "
                       f"--resume, or start over with --overwrite (deletes it)")
    raise RunError(f"--out {out_dir}: holds an earlier run; pass --overwrite to replace it (deletes its outputs), "
                   f"or choose another --out")


def remove_run_outputs(out_dir: Path) -> None:
    """Delete an earlier run's outputs (only ever called on a run folder, under its lock), so that a
    fresh run never leaves the old run's meshes to be evaluated."""
    if not is_run_folder(out_dir):
        raise RunError(f"{out_dir}: not a priormap run folder; refusing to delete anything in it")
    for name in RUN_OUTPUTS:
        if name != MARKER:
            (out_dir / name).unlink(missing_ok=True)
    for folder in [*(out_dir / name for name in RUN_OUTPUT_FOLDERS), *out_dir.glob("meshes_frame_*")]:
        if folder.is_dir():
            shutil.rmtree(folder)
    (out_dir / MARKER).unlink(missing_ok=True)  # last: an interrupted clean-up still marks a run folder


@contextlib.contextmanager
def locked(out_dir: Path) -> Iterator[None]:
    """Hold the run folder's lock (created with the folder); RunError naming the holder if another
    process holds it. Temporary files of killed writers are removed once it is held."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise RunError(f"--out {out_dir}: cannot create the run folder ({error.strerror})") from None
    try:
        with file_lock.exclusive(out_dir / LOCK_FILE, 0.0, f"run folder {out_dir}"):
            remove_partial_files(out_dir)
            yield
    except file_lock.LockHeld as error:
        raise RunError(f"{error}") from None
    except file_lock.LockUnavailable as error:
        raise RunError(f"{error}") from None


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def provenance(sequence_dir: Path) -> dict:
    """What a run is made from beyond its path: the scene.json checksum and the generator's seed
    (None for layouts without a scene.json)."""
    scene_json = Path(sequence_dir) / "scene.json"
    if not scene_json.is_file():
        return {"scene_json_sha256": None, "generator_seed": None}
    try:
        generator = json.loads(scene_json.read_text()).get("generator", {})
    except (OSError, ValueError, AttributeError):
        generator = {}
    seed = generator.get("seed") if isinstance(generator, dict) else None
    return {"scene_json_sha256": file_sha256(scene_json), "generator_seed": seed}
