"""One reconstruction run: a sequence in, a run folder out (the logic behind tools/reconstruct.py).

Any registered method (engine.methods.base: 'ours', 'tsdf', ...) runs through the method protocol;
what a method can do beyond stepping and meshing (resume, mesh snapshots) is read from its
capabilities, never from its name.

Run folder:
  config.json            resolved config (mapper settings, dataset, method, seed) — the only input
                         later tools need
  meshes/obj_<id>.ply    per-object coloured meshes, world frame
  scene.ply              all objects + background
  background.ply         the background model's mesh alone (instance 0; ours, when it holds a surface)
  timings.json           per-frame milliseconds by phase (data, warp, optimisation, meshing) and means
  losses.jsonl           per frame: loss terms (depth, colour, mask, total) of every object
  checkpoint.npz         latest method state (methods that resume: ours), for --resume
  objects.json           ours: every object seen or in the ground truth, whether it got a mesh and
                         why not (engine/object_report.py; the CLI's summary lists those without)
  priors.json            with a library (priors.library): per object, retrieval/registration
                         attempts and the entry it was initialised from (method report)
  meshes_frame_<i>/      intermediate meshes when meshing.every_n_frames > 0 (methods with snapshots)
  scene.glb              all meshes as one glTF scene, a node per object (engine/scene_export.py)
  plots/                 loss curves, ms per frame by phase, objects over time (engine/run_plots.py)
"""
import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np
import trimesh

from engine import checkpoint as checkpoints
from kernels.common.atomic_io import write_json, write_text, write_with
from engine.backend import select
from engine.config import MapperConfig, to_dict
from engine.datasets import open_sequence
from engine.datasets.instance_names import instance_class_names
from engine.meshing import scene_mesh
from engine.methods.base import MethodError, method_info
from engine.run_plots import plot_run
from engine.scene_export import write_scene_glb
from engine.viewer import object_boxes



class RunError(RuntimeError):
    """A run cannot start or resume as asked (the message says why and what to do)."""


@dataclasses.dataclass
class RunResult:
    out_dir: Path
    frames: int
    meshes: dict
    timings: dict
    reports: dict = dataclasses.field(default_factory=dict)
    """The method's extra outputs written to the run folder (file name -> JSON), e.g. objects.json."""


def _write_mesh(path: Path, mesh: trimesh.Trimesh) -> None:
    write_with(path, lambda tmp: mesh.export(tmp, file_type="ply"))


def _resolved(config: MapperConfig, sequence, method: str, frames: int, layout: str) -> dict:
    return {"method": method, "seed": config.seed, "backend": config.backend,
            "dataset": {"path": str(sequence.path), "layout": layout, "frames": frames},
            "mapper": to_dict(config)}


def _progress(total: int, enabled: bool):
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)
    return Progress(TextColumn("[bold]reconstruct"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[rate]:.2f} frames/s"), TimeElapsedColumn(), TextColumn("ETA"),
                    TimeRemainingColumn(), disable=not enabled, transient=False)


def _summary(per_frame: list[dict]) -> dict:
    phases = sorted({phase for row in per_frame for phase in row if phase != "frame"})
    means = {f"{phase}_ms": float(np.mean([row.get(phase, 0.0) for row in per_frame])) for phase in phases}
    means["total_ms"] = float(np.mean([sum(v for k, v in row.items() if k != "frame") for row in per_frame])) \
        if per_frame else 0.0
    return means


def reconstruct(dataset, out_dir, *, config: MapperConfig, method: str = "ours", frames: int | None = None,
                resume: bool = False, layout: str = "auto", intrinsics=None, progress: bool = True,
                log=print, recorder=None) -> RunResult:
    """Run `method` (a registered name, engine.methods.base) over the first `frames` frames of
    `dataset` into the run folder `out_dir` (module docstring); `resume` continues an interrupted
    run of a method that checkpoints. RunError when the run cannot start or resume as asked.

    recorder: an engine.viewer.RunRecorder fed every frame (None: nothing is logged); the caller opens
    and closes it."""
    try:
        info = method_info(method)
    except MethodError as error:
        raise RunError(str(error)) from None
    capabilities = info.capabilities
    out_dir = Path(out_dir)
    sequence = open_sequence(dataset, layout=layout, intrinsics=intrinsics)
    total = len(sequence) if frames is None else min(int(frames), len(sequence))
    if total <= 0:
        raise RunError(f"{sequence.path}: no frames to reconstruct (--frames {frames})")
    resolved = _resolved(config, sequence, method, total, sequence.layout)
    checkpoint_path = out_dir / "checkpoint.npz"
    if resume:
        if not capabilities.resume:
            raise RunError(f"--resume is not supported by --method {method} ({capabilities.no_resume_reason})")
        saved_config = out_dir / "config.json"
        if not saved_config.exists() or not checkpoint_path.exists():
            raise RunError(f"{out_dir}: nothing to resume (need config.json and checkpoint.npz)")
        previous = json.loads(saved_config.read_text())
        if previous != json.loads(json.dumps(resolved)):
            raise RunError(f"{saved_config}: the saved config differs from this invocation's; resume with the "
                           f"same dataset, --frames, --config and --seed")
    backend = select(config.backend)  # before writing anything: a missing GPU leaves no half run behind
    if not resume:
        _remove_previous_outputs(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "config.json", resolved)
    try:
        mapper = info.create(config, sequence, backend.warp_device)
    except MethodError as error:
        raise RunError(str(error)) from None

    per_frame: list[dict] = []
    loss_log: list[dict] = []
    if resume:
        arrays, header = checkpoints.load(checkpoint_path)
        mapper.load_state_dict(arrays, header["mapper"])
        per_frame, loss_log = header["timings"], header["losses"]
        log(f"resuming {out_dir} at frame {len(per_frame)}")
    start_frame = len(per_frame)  # one row per frame taken, saved with the method's state

    def save_checkpoint():
        arrays, header = mapper.state_dict()
        checkpoints.save(checkpoint_path, arrays, {"mapper": header, "timings": per_frame, "losses": loss_log})
        write_losses()

    def write_losses():
        write_text(out_dir / "losses.jsonl", "".join(json.dumps(row) + "\n" for row in loss_log))

    if recorder is not None:
        recorder.begin(sequence.path.name, sequence.intrinsics, total)
    run_start = time.perf_counter()
    with _progress(total, progress) as bar:
        task = bar.add_task("frames", total=total, completed=start_frame, rate=0.0)
        for index in range(start_frame, total):
            load_start = time.perf_counter()
            frame = sequence[index]
            timings = {"data": (time.perf_counter() - load_start) * 1e3}
            report = mapper.step(frame)
            for phase, milliseconds in report.timings_ms.items():
                timings[phase] = timings.get(phase, 0.0) + milliseconds
            row = report.log_row()
            if row is not None:
                loss_log.append({"frame": index, **row})
            for message in report.messages:
                log(f"frame {index}: {message}")
            timings["frame"] = index
            if capabilities.mesh_snapshots and _due(config.meshing.every_n_frames, index, total):
                mesh_start = time.perf_counter()
                snapshot = _write_meshes(out_dir / f"meshes_frame_{index + 1}", mapper, backend.warp_device,
                                         write_scene=False)
                timings["meshing"] = (time.perf_counter() - mesh_start) * 1e3
                if recorder is not None:
                    recorder.log_meshes(frame.index, snapshot)
            if recorder is not None:  # its cost is the run's 'viewer' phase
                viewer_start = time.perf_counter()
                boxes = object_boxes(mapper.object_records(), instance_class_names(sequence))
                recorder.log_frame(frame, boxes, loss_log[-1] if row is not None else None, timings)
                timings["viewer"] = (time.perf_counter() - viewer_start) * 1e3
            per_frame.append(timings)
            if capabilities.resume and _due(config.checkpoint.every_n_frames, index, total):
                save_checkpoint()
            done = index + 1 - start_frame
            bar.update(task, completed=index + 1, rate=done / max(time.perf_counter() - run_start, 1e-9))

    mesh_start = time.perf_counter()
    meshes = _write_meshes(out_dir, mapper, backend.warp_device)
    final_meshing_ms = (time.perf_counter() - mesh_start) * 1e3
    if capabilities.resume:
        save_checkpoint()
    else:
        write_losses()
    reports = mapper.report()
    for name, content in reports.items():
        write_json(out_dir / name, content)
    timings = {"per_frame": per_frame, "mean": _summary(per_frame), "final_meshing_ms": final_meshing_ms,
               "frames": total, "method": method, "backend": config.backend}
    write_json(out_dir / "timings.json", timings)
    # Both made from the run folder's own files.
    write_scene_glb(out_dir, instance_class_names(sequence))
    plot_run(out_dir)
    if recorder is not None:
        recorder.finish(out_dir)
    return RunResult(out_dir, total, meshes, timings, reports)


def _due(every: int, index: int, total: int) -> bool:
    """Whether a periodic output (every `every` frames, 0 = never) is due after frame `index`; the
    last frame's is the run's final output."""
    return bool(every) and (index + 1) % every == 0 and index + 1 < total


def _remove_previous_outputs(out_dir: Path) -> None:
    """A fresh run into an old run folder must not leave the old run's meshes to be evaluated."""
    if not out_dir.is_dir():
        return
    for name in ("checkpoint.npz", "scene.ply", "background.ply", "timings.json", "losses.jsonl", "config.json",
                 "priors.json", "objects.json", "scene.glb"):
        (out_dir / name).unlink(missing_ok=True)
    for folder in [out_dir / "meshes", out_dir / "eval", out_dir / "plots", *out_dir.glob("meshes_frame_*")]:
        if folder.is_dir():
            shutil.rmtree(folder)


def _write_meshes(folder: Path, mapper, warp_device: str, write_scene: bool = True) -> dict:
    meshes = mapper.meshes(warp_device)
    # Intermediate snapshots hold objects only: the room-sized background mesh is the slow part.
    background = mapper.background_mesh(warp_device) if write_scene else None
    mesh_dir = folder / "meshes" if write_scene else folder
    for instance_id, mesh in meshes.items():
        if mesh is not None:
            _write_mesh(mesh_dir / f"obj_{instance_id}.ply", mesh)
    if write_scene:
        scene = scene_mesh(list(meshes.values()) + [background])
        if len(scene.faces):
            _write_mesh(folder / "scene.ply", scene)
        if background is not None and len(background.faces):
            _write_mesh(folder / "background.ply", background)  # scored alone by the evaluator
    return meshes
