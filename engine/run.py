"""One reconstruction run: a sequence in, a run folder out (the logic behind tools/reconstruct.py).

Run folder:
  config.json            resolved config (mapper settings, dataset, method, seed) — the only input
                         later tools need
  meshes/obj_<id>.ply    per-object coloured meshes, world frame
  scene.ply              all objects + background
  background.ply         the background model's mesh alone (instance 0; ours, when it holds a surface)
  timings.json           per-frame milliseconds by phase (data, warp, optimisation, meshing) and means
  losses.jsonl           per frame: loss terms (depth, colour, mask, total) of every object
  checkpoint.npz         latest mapper state (ours only), for --resume
  priors.json            with a library (priors.library): per object, retrieval/registration
                         attempts and the entry it was initialised from
  meshes_frame_<i>/      intermediate meshes when meshing.every_n_frames > 0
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
from engine.atomic_io import write_json, write_text, write_with
from engine.backend import select
from engine.config import MapperConfig, to_dict
from engine.datasets import open_sequence
from engine.datasets.instance_names import instance_class_names
from engine.meshing import scene_mesh
from engine.run_plots import plot_run
from engine.scene_export import write_scene_glb
from engine.viewer import object_boxes

METHODS = ("ours", "tsdf")


class RunError(RuntimeError):
    """A run cannot start or resume as asked (the message says why and what to do)."""


@dataclasses.dataclass
class RunResult:
    out_dir: Path
    frames: int
    meshes: dict
    timings: dict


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
    """recorder: an engine.viewer.RunRecorder fed every frame (None: nothing is logged); the caller
    opens and closes it."""
    if method not in METHODS:
        raise RunError(f"--method must be one of {METHODS}, got {method!r}")
    out_dir = Path(out_dir)
    sequence = open_sequence(dataset, layout=layout, intrinsics=intrinsics)
    total = len(sequence) if frames is None else min(int(frames), len(sequence))
    if total <= 0:
        raise RunError(f"{sequence.path}: no frames to reconstruct (--frames {frames})")
    resolved = _resolved(config, sequence, method, total, sequence.layout)
    checkpoint_path = out_dir / "checkpoint.npz"
    if resume:
        if method != "ours":
            raise RunError("--resume is only supported for --method ours (TSDF runs take seconds; rerun them)")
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

    if method == "ours":
        from engine.library.store import LibraryError
        from engine.mapper import Mapper
        try:
            mapper = Mapper(config, sequence.intrinsics, sequence.intrinsics.height, sequence.intrinsics.width,
                            warp_device=backend.warp_device, class_names=sequence.class_names,
                            ground_truth=sequence.objects)
        except LibraryError as error:
            raise RunError(f"object priors: {error}") from None
    else:
        from engine.baselines.tsdf import TSDFConfig, TSDFObjectMapper, gt_object_boxes
        if not sequence.objects:
            raise RunError(f"{sequence.path}: the TSDF baseline needs object extents known in advance "
                           f"(scene.json objects with GT meshes), as in the paper's baseline")
        mapper = TSDFObjectMapper(TSDFConfig(), gt_object_boxes(sequence.objects),
                                  background_classes=sequence.background_classes)

    per_frame: list[dict] = []
    loss_log: list[dict] = []
    start_frame = 0
    if resume:
        arrays, header = checkpoints.load(checkpoint_path)
        mapper.load_state_dict(arrays, header["mapper"])
        per_frame, loss_log = header["timings"], header["losses"]
        start_frame = mapper.frames_seen
        log(f"resuming {out_dir} at frame {start_frame}")

    def save_checkpoint():
        arrays, header = mapper.state_dict()
        checkpoints.save(checkpoint_path, arrays, {"mapper": header, "timings": per_frame, "losses": loss_log})
        write_text(out_dir / "losses.jsonl", "".join(json.dumps(row) + "\n" for row in loss_log))

    skipped_logged: set[int] = set()
    if recorder is not None:  # [viewer hook 1/4: engine.viewer RunRecorder.begin]
        recorder.begin(sequence.path.name, sequence.intrinsics, total)
    run_start = time.perf_counter()
    with _progress(total, progress) as bar:
        task = bar.add_task("frames", total=total, completed=start_frame, rate=0.0)
        for index in range(start_frame, total):
            load_start = time.perf_counter()
            frame = sequence[index]
            load_ms = (time.perf_counter() - load_start) * 1e3
            if method == "ours":
                report = mapper.step(frame)
                timings = dict(report.timings_ms)
                timings["data"] += load_ms
                loss_log.append({"frame": index, "losses": {str(k): v for k, v in report.losses.items()},
                                 "created": report.created, "grew": report.grew,
                                 "skipped": {str(k): v for k, v in report.skipped.items()},
                                 "priors": [match.to_json() for match in report.priors]})
                for match in report.priors:
                    outcome = f"initialised from {match.entry_name}" if match.success else match.reason
                    log(f"frame {index}: object {match.instance_id}: {outcome} ({match.seconds:.1f} s)")
                for instance_id, pixels in report.skipped.items():
                    if instance_id not in skipped_logged:
                        skipped_logged.add(instance_id)
                        log(f"frame {index}: instance {instance_id} skipped: {pixels} mask pixels < "
                            f"{config.objects.min_mask_pixels} (logged once per instance)")
            else:
                fused_s = mapper.step(frame)
                timings = {"data": load_ms, "fusion": float(fused_s) * 1e3}
            timings["frame"] = index
            meshing_every = config.meshing.every_n_frames
            if method == "ours" and meshing_every and (index + 1) % meshing_every == 0 and index + 1 < total:
                mesh_start = time.perf_counter()
                snapshot = _write_meshes(out_dir / f"meshes_frame_{index + 1}", mapper, backend.warp_device,
                                         write_scene=False)
                timings["meshing"] = (time.perf_counter() - mesh_start) * 1e3
                if recorder is not None:  # [viewer hook 2/4: the --mesh-every meshes]
                    recorder.log_meshes(frame.index, snapshot)
            if recorder is not None:  # [viewer hook 3/4: one call per frame; its cost is the 'viewer' phase]
                viewer_start = time.perf_counter()
                boxes = object_boxes(mapper.records.values(), instance_class_names(sequence)) \
                    if method == "ours" else []
                recorder.log_frame(frame, boxes, loss_log[-1] if method == "ours" else None, timings)
                timings["viewer"] = (time.perf_counter() - viewer_start) * 1e3
            per_frame.append(timings)
            every = config.checkpoint.every_n_frames
            if method == "ours" and every and (index + 1) % every == 0 and index + 1 < total:
                save_checkpoint()
            done = index + 1 - start_frame
            bar.update(task, completed=index + 1, rate=done / max(time.perf_counter() - run_start, 1e-9))

    mesh_start = time.perf_counter()
    meshes = _write_meshes(out_dir, mapper, backend.warp_device, method=method)
    final_meshing_ms = (time.perf_counter() - mesh_start) * 1e3
    if method == "ours":
        save_checkpoint()
        if mapper.priors is not None:
            write_json(out_dir / "priors.json", mapper.priors.report())
    else:
        write_text(out_dir / "losses.jsonl", "")
    timings = {"per_frame": per_frame, "mean": _summary(per_frame), "final_meshing_ms": final_meshing_ms,
               "frames": total, "method": method, "backend": config.backend}
    write_json(out_dir / "timings.json", timings)
    # [results-out hook: scene.glb and plots/, both made from the run folder's files]
    write_scene_glb(out_dir, instance_class_names(sequence))
    plot_run(out_dir)
    if recorder is not None:  # [viewer hook 4/4: final meshes, library entries, summary]
        recorder.finish(out_dir)
    return RunResult(out_dir, total, meshes, timings)


def _remove_previous_outputs(out_dir: Path) -> None:
    """A fresh run into an old run folder must not leave the old run's meshes to be evaluated."""
    if not out_dir.is_dir():
        return
    for name in ("checkpoint.npz", "scene.ply", "background.ply", "timings.json", "losses.jsonl", "config.json",
                 "priors.json", "scene.glb"):
        (out_dir / name).unlink(missing_ok=True)
    for folder in [out_dir / "meshes", out_dir / "eval", out_dir / "plots", *out_dir.glob("meshes_frame_*")]:
        if folder.is_dir():
            shutil.rmtree(folder)


def _write_meshes(folder: Path, mapper, warp_device: str, method: str = "ours", write_scene: bool = True) -> dict:
    if method == "ours":
        meshes = mapper.extract_meshes(warp_device)
        # Intermediate snapshots hold objects only: the room-sized background mesh is the slow part.
        background = mapper.extract_background_mesh(warp_device) if write_scene else None
    else:
        meshes = mapper.meshes()
        background = mapper.scene_mesh()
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
