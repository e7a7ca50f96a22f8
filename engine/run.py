"""One reconstruction run: a sequence in, a run folder out (the logic behind tools/reconstruct.py).

Any registered method (engine.methods.base: 'ours', 'tsdf', ...) runs through the method protocol;
what a method can do beyond stepping and meshing (resume, mesh snapshots) is read from its
capabilities, never from its name.

Run folder (engine/output_folder.py: what may be written into, the lock, provenance):
  run.json               marker: format tag, status 'running' until the last output is written,
                         then 'finished', frames done (only a folder holding it is ever cleaned)
  .lock                  held by the writing process (names its PID); gone when it ends
  config.json            resolved config (mapper settings, method, seed, dataset path, scene.json
                         sha256, generator seed) — the only input later tools need
  meshes/obj_<id>.ply    per-object coloured meshes, world frame
  scene.ply              all objects + background
  background.ply         the background model's mesh alone (instance 0; ours, when it holds a surface)
  timings.json           per-frame milliseconds by phase (data, warp, optimisation, meshing) and means
  losses.jsonl           per frame: loss terms (depth, colour, mask, total) of every object
  checkpoint.npz         latest method state (methods that resume: ours), for --resume; every
                         checkpoint.every_n_frames frames and at the end (0: never)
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
import time
from pathlib import Path

import numpy as np
import trimesh

from engine import checkpoint as checkpoints
from kernels.common.atomic_io import write_json, write_text, write_with
from engine.backend import select
from engine.config import MapperConfig, to_dict
from engine import output_folder
from engine.datasets import open_sequence
from engine.datasets.checks import check_inputs
from engine.datasets.instance_names import instance_class_names
from engine.meshing import scene_mesh
from engine.methods.base import MethodError, method_info
from engine.output_folder import RunError
from engine.run_plots import plot_run
from engine.scene_export import write_scene_glb
from engine.viewer import object_boxes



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
    dataset = {"path": str(sequence.path), "layout": layout, "frames": frames, **output_folder.provenance(sequence.path)}
    return {"method": method, "seed": config.seed, "backend": config.backend, "dataset": dataset,
            "mapper": to_dict(config)}


def _same_run(previous: dict, resolved: dict) -> bool:
    """Whether a saved config.json is this invocation's (a run saved before provenance was recorded
    is compared without it)."""
    current = json.loads(json.dumps(resolved))
    if isinstance(previous.get("dataset"), dict):
        for key in output_folder.provenance(Path(".")):
            if key not in previous["dataset"]:
                current["dataset"].pop(key, None)
    return previous == current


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
                resume: bool = False, overwrite: bool = False, layout: str = "auto", intrinsics=None,
                progress: bool = True, log=print, recorder=None, check_frames: str = "headers") -> RunResult:
    """Run `method` (a registered name, engine.methods.base) over the first `frames` frames of
    `dataset` into the run folder `out_dir` (module docstring); `resume` continues an interrupted
    run of a method that checkpoints, `overwrite` replaces an earlier run in `out_dir` (a folder
    that is not a run folder is never written into: engine.output_folder). RunError when the run cannot
    start or resume as asked. `check_frames`: how every frame's files are checked before the run
    starts ('headers': sizes, dtypes and PNG headers; 'full': every image decoded; 'none').

    recorder: an engine.viewer.RunRecorder fed every frame (None: nothing is logged); the caller opens
    and closes it."""
    try:
        info = method_info(method)
    except MethodError as error:
        raise RunError(str(error)) from None
    capabilities = info.capabilities
    out_dir = Path(out_dir)
    if resume and not capabilities.resume:
        raise RunError(f"--resume is not supported by --method {method} ({capabilities.no_resume_reason})")
    output_folder.check_target(out_dir, resume=resume, overwrite=overwrite)  # before reading any input
    sequence = open_sequence(dataset, layout=layout, intrinsics=intrinsics)
    total = len(sequence) if frames is None else min(int(frames), len(sequence))
    if total <= 0:
        raise RunError(f"{sequence.path}: no frames to reconstruct (--frames {frames})")
    check_inputs(sequence, total, mode=check_frames)
    resolved = _resolved(config, sequence, method, total, sequence.layout)
    backend = select(config.backend)  # before writing anything: a missing GPU leaves no half run behind
    with output_folder.locked(out_dir):
        output_folder.check_target(out_dir, resume=resume, overwrite=overwrite)  # again, now that no one else writes
        return _run(info, sequence, out_dir, config, resolved, backend, method=method, total=total, resume=resume,
                    progress=progress, log=log, recorder=recorder)


def _run(info, sequence, out_dir: Path, config: MapperConfig, resolved: dict, backend, *, method: str, total: int,
         resume: bool, progress: bool, log, recorder) -> RunResult:
    capabilities = info.capabilities
    checkpoint_path = out_dir / "checkpoint.npz"
    if resume:
        saved_config = out_dir / "config.json"
        if not saved_config.exists() or not checkpoint_path.exists():
            raise RunError(f"{out_dir}: nothing to resume (need config.json and checkpoint.npz)")
        try:
            previous = json.loads(saved_config.read_text())
        except ValueError as error:
            raise RunError(f"{saved_config}: unreadable ({error}); start over with --overwrite") from None
        if not isinstance(previous, dict) or not _same_run(previous, resolved):
            raise RunError(f"{saved_config}: the saved config differs from this invocation's; resume with the "
                           f"same dataset, --frames, --config and --seed")
        try:
            arrays, header = checkpoints.load(checkpoint_path)
        except checkpoints.CheckpointError as error:
            raise RunError(f"{error}; start over with --overwrite") from None
    elif output_folder.is_run_folder(out_dir):
        output_folder.remove_run_outputs(out_dir)
    frames_done = len(header.get("timings") or []) if resume else 0
    output_folder.write_marker(out_dir, output_folder.RUNNING, frames_done, total, method)
    write_json(out_dir / "config.json", resolved)
    try:
        mapper = info.create(config, sequence, backend.warp_device)
    except MethodError as error:
        raise RunError(str(error)) from None

    per_frame: list[dict] = []
    loss_log: list[dict] = []
    if resume:
        try:
            mapper.load_state_dict(arrays, header["mapper"])
            per_frame, loss_log = header["timings"], header["losses"]
        except (KeyError, TypeError, ValueError) as error:
            raise RunError(f"{checkpoint_path}: does not hold this run's state ({type(error).__name__}: {error}); "
                           f"start over with --overwrite") from None
        log(f"resuming {out_dir} at frame {len(per_frame)}")
    start_frame = len(per_frame)  # one row per frame taken, saved with the method's state

    def save_checkpoint():
        arrays, header = mapper.state_dict()
        checkpoints.save(checkpoint_path, arrays, {"mapper": header, "timings": per_frame, "losses": loss_log})
        write_losses()
        output_folder.write_marker(out_dir, output_folder.RUNNING, len(per_frame), total, method)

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

    finish_start = time.perf_counter()
    finished = mapper.finish() if hasattr(mapper, "finish") else {}
    finish_ms = (time.perf_counter() - finish_start) * 1e3
    if finished:
        log(f"end of stream: {len(finished)} object(s) trained up to optim.finish_min_steps "
            f"({sum(finished.values())} object steps, {finish_ms / 1e3:.1f} s): "
            + ", ".join(f"{instance_id} +{steps}" for instance_id, steps in sorted(finished.items())))
    mesh_start = time.perf_counter()
    meshes = _write_meshes(out_dir, mapper, backend.warp_device)
    final_meshing_ms = (time.perf_counter() - mesh_start) * 1e3
    if capabilities.resume and config.checkpoint.every_n_frames > 0:  # 0 = never, not even at the end
        save_checkpoint()
    else:
        write_losses()
    if not any(mesh is not None for mesh in meshes.values()):
        log(f"warning: no object meshes: no object was reconstructed from {total} frames of {sequence.path} "
            f"(check the depth scale, intrinsics and instance masks)")
    reports = mapper.report()
    for name, content in reports.items():
        write_json(out_dir / name, content)
    timings = {"per_frame": per_frame, "mean": _summary(per_frame), "final_meshing_ms": final_meshing_ms,
               "finish_ms": finish_ms, "finish_steps": {str(k): v for k, v in sorted(finished.items())},
               "frames": total, "method": method, "backend": config.backend}
    write_json(out_dir / "timings.json", timings)
    # Both made from the run folder's own files.
    write_scene_glb(out_dir, instance_class_names(sequence))
    plot_run(out_dir)
    if recorder is not None:
        recorder.finish(out_dir)
    output_folder.write_marker(out_dir, output_folder.FINISHED, total, total, method)  # last: the run is complete
    return RunResult(out_dir, total, meshes, timings, reports)


def _due(every: int, index: int, total: int) -> bool:
    """Whether a periodic output (every `every` frames, 0 = never) is due after frame `index`; the
    last frame's is the run's final output."""
    return bool(every) and (index + 1) % every == 0 and index + 1 < total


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
