"""Evaluate a run folder written by `tools/reconstruct.py` against the scene's ground truth.

Run folder: `config.json` (with `dataset.path`, `method`, `seed`), `meshes/obj_<id>.ply` (world
frame), `scene.ply` (the whole reconstructed scene: objects + background). Ground truth: the sequence's `scene.json` (objects
with their world-frame GT meshes; `scene_mesh` = the whole scene, objects + floor + walls, as
`scenes.generator` writes it) read through `engine.datasets`.

Seen parts: the GT meshes and the reconstructed meshes are culled alike, with the frames the run
used (`dataset.frames` of its config.json; every `frame_stride`-th), see `engine.evaluation.metrics`.

Object level: every GT object listed in scene.json is evaluated; one without a reconstructed
mesh counts as fully incomplete (see `engine.evaluation.metrics`). A reconstructed
`obj_<id>.ply` whose id is not a GT object is refused. Scene level: the GT scene mesh against the
run's scene.ply (objects + background); a run without scene.ply falls back to its object meshes.
Background level (runs that wrote background.ply): the GT scene minus the GT objects (walls, floor)
against the background model's mesh alone, with the scene's sampling and culling settings.
"""
from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from engine.datasets import open_sequence
from engine.datasets.scene_json import read_scene_json
from engine.evaluation.config import EvaluationConfig
from engine.evaluation.metrics import (PROTOCOLS, EvaluationError, PreparedMesh, all_metrics, has_surface,
                                       mean_metrics)
from engine.evaluation.visibility import SeenOracle
from engine.output_folder import file_sha256, unfinished_reason

OBJECT_MESH = re.compile(r"^obj_(\d+)\.ply$")


def load_mesh(path: Path, what: str) -> trimesh.Trimesh:
    """A triangle mesh from `path` (scenes concatenated), or EvaluationError naming the file."""
    if not path.is_file():
        raise EvaluationError(f"{what}: file not found: {path}")
    try:
        loaded = trimesh.load(path, process=False, force="mesh")
    except Exception as error:  # trimesh raises many types for unreadable files
        raise EvaluationError(f"{what}: cannot read mesh {path} ({type(error).__name__}: {error})") from error
    if not isinstance(loaded, trimesh.Trimesh):
        raise EvaluationError(f"{what}: {path} holds no triangle mesh")
    return loaded


def read_run_config(run_dir: Path) -> dict:
    path = run_dir / "config.json"
    if not path.is_file():
        raise EvaluationError(f"{run_dir} is not a run folder: {path} not found")
    try:
        config = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise EvaluationError(f"{path}: cannot parse JSON ({error})") from error
    dataset_path = config.get("dataset", {}).get("path") if isinstance(config.get("dataset"), dict) else None
    if not isinstance(dataset_path, str) or not dataset_path:
        raise EvaluationError(f"{path}: field 'dataset.path' (the input sequence folder) is missing")
    return config


def resolve_sequence_dir(gt_dir: Path, run_config: dict) -> Path:
    """The sequence folder to evaluate against.

    `gt_dir` is either a sequence folder (holds scene.json) or a scene folder holding several
    sequences, in which case the one named like the run's `dataset.path` folder is used.
    """
    gt_dir = Path(gt_dir)
    if (gt_dir / "scene.json").is_file():
        return gt_dir
    if not gt_dir.is_dir():
        raise EvaluationError(f"ground truth folder not found: {gt_dir}")
    sequence_name = Path(run_config["dataset"]["path"]).name
    candidate = gt_dir / sequence_name
    if (candidate / "scene.json").is_file():
        return candidate
    available = sorted(p.name for p in gt_dir.iterdir() if (p / "scene.json").is_file())
    raise EvaluationError(f"{gt_dir}: no sequence '{sequence_name}' (the run's dataset.path is "
                          f"{run_config['dataset']['path']}); sequences here: {available or 'none'}")


def reconstructed_object_paths(run_dir: Path) -> dict[int, Path]:
    mesh_dir = run_dir / "meshes"
    if not mesh_dir.is_dir():
        return {}
    paths = {}
    for path in sorted(mesh_dir.iterdir()):
        match = OBJECT_MESH.match(path.name)
        if match:
            paths[int(match.group(1))] = path
    return paths


def _scene_mesh_path(sequence) -> Path | None:
    path = getattr(sequence, "scene_mesh", None)
    if path is None and (Path(sequence.path) / "scene.json").is_file():
        path = read_scene_json(Path(sequence.path) / "scene.json").scene_mesh
    return None if path is None else Path(path)


def background_gt_mesh(scene: trimesh.Trimesh, objects: list[trimesh.Trimesh],
                       tolerance_m: float = 1e-5) -> trimesh.Trimesh | None:
    """The GT scene minus its objects: faces of `scene` not all of whose vertices are object-mesh
    vertices (the generator writes scene.ply as the objects' meshes plus floor and walls)."""
    object_vertices = np.concatenate([np.asarray(mesh.vertices) for mesh in objects]) if objects else np.zeros((0, 3))
    if len(object_vertices) == 0:
        return scene
    distance, _ = cKDTree(object_vertices).query(np.asarray(scene.vertices), distance_upper_bound=tolerance_m)
    on_object = np.isfinite(distance)
    keep = ~np.all(on_object[scene.faces], axis=1)
    if not keep.any():
        return None
    return scene.submesh([np.flatnonzero(keep)], append=True)


def _concatenate(meshes: list[trimesh.Trimesh | None]) -> trimesh.Trimesh | None:
    present = [m for m in meshes if has_surface(m)]
    if not present:
        return None
    return trimesh.util.concatenate(present) if len(present) > 1 else present[0]


def check_run_finished(run_dir: Path) -> None:
    """EvaluationError when the run was killed or is still running (its meshes are missing or stale)."""
    reason = unfinished_reason(run_dir)
    if reason is not None:
        raise EvaluationError(f"{run_dir}: {reason}; resume it (reconstruct --resume) before evaluating, or pass "
                              f"--allow-unfinished to score whatever meshes it holds")


def check_own_ground_truth(run_config: dict, sequence_dir: Path) -> None:
    """EvaluationError when `sequence_dir`'s scene.json is not the one the run was made from (its
    checksum, recorded in config.json, differs). Runs recorded without a checksum are not checked."""
    dataset = run_config.get("dataset", {})
    recorded = dataset.get("scene_json_sha256")
    scene_json = sequence_dir / "scene.json"
    if not recorded or not scene_json.is_file():
        return
    found = file_sha256(scene_json)
    if found != recorded:
        seed = dataset.get("generator_seed")
        raise EvaluationError(f"{scene_json}: not the ground truth of this run (the run was made from "
                              f"{dataset.get('path')}, scene.json sha256 {recorded[:12]}..., generator seed {seed}; "
                              f"this one's sha256 is {found[:12]}...). Pass --force-gt to evaluate against it anyway")


def evaluate_run(run_dir: str | Path, gt_dir: str | Path, config: EvaluationConfig = EvaluationConfig(),
                 *, progress=None, force_gt: bool = False, allow_unfinished: bool = False) -> dict:
    """Compute every metric of a run; returns the metrics.json dict (nothing is written here).

    Refused (EvaluationError) for a run that did not finish unless `allow_unfinished`, and for
    ground truth that is not the run's own (engine.output_folder.provenance) unless `force_gt`.
    `progress(message)`, if given, is called with a line before each stage.
    """
    say = progress or (lambda message: None)
    run_dir = Path(run_dir)
    run_config = read_run_config(run_dir)
    if not allow_unfinished:
        check_run_finished(run_dir)
    sequence_dir = resolve_sequence_dir(Path(gt_dir), run_config)
    if not force_gt:
        check_own_ground_truth(run_config, sequence_dir)
    sequence = open_sequence(sequence_dir)
    gt_objects = {info.instance_id: info for info in sequence.objects}
    if not gt_objects:
        raise EvaluationError(f"{sequence_dir / 'scene.json'}: lists no ground-truth objects")
    for info in gt_objects.values():
        if not Path(info.mesh).is_file():
            raise EvaluationError(f"GT mesh of object {info.instance_id} ({info.name}) not found: {info.mesh}")
    rec_paths = reconstructed_object_paths(run_dir)
    unknown = sorted(set(rec_paths) - set(gt_objects))
    if unknown:
        raise EvaluationError(
            f"{run_dir / 'meshes'}: reconstructed object id(s) {unknown} ({[rec_paths[i].name for i in unknown]}) "
            f"are not ground-truth objects of {sequence_dir / 'scene.json'} (GT ids: {sorted(gt_objects)}); "
            f"was the run made from this sequence?")

    started = time.perf_counter()
    say(f"preparing {len(gt_objects)} GT object meshes and their reconstructions")
    object_settings = dict(density_per_m2=config.object_density_per_m2, max_edge_m=config.object_face_max_edge_m,
                           max_points=config.max_points)
    prepared = {
        k: PreparedMesh.from_mesh(load_mesh(Path(info.mesh), f"GT object {k} ({info.name})"), seed=config.seed + k,
                                  what=f"GT object {k} ({info.name})", **object_settings)
        for k, info in sorted(gt_objects.items())}
    reconstructions = {k: load_mesh(path, f"reconstructed object {k}") for k, path in rec_paths.items()}
    prepared_rec = {k: PreparedMesh.optional(mesh, seed=config.seed + k, what=f"reconstructed object {k}",
                                             **object_settings)
                    for k, mesh in reconstructions.items()}
    prepared_rec = {k: mesh for k, mesh in prepared_rec.items() if mesh is not None}

    scene_path = _scene_mesh_path(sequence)
    scene_gt = scene_rec = background_gt = background_rec = None
    rec_scene_file = None
    if config.evaluate_scene and scene_path is not None:
        say("preparing the GT scene mesh and the reconstructed scene")
        scene_settings = dict(density_per_m2=config.scene_density_per_m2, max_edge_m=config.scene_face_max_edge_m,
                              max_points=config.max_points, seed=config.seed)
        scene_gt = PreparedMesh.from_mesh(load_mesh(scene_path, "GT scene mesh"), what="GT scene", **scene_settings)
        rec_scene_path = run_dir / "scene.ply"
        rec_scene_file = load_mesh(rec_scene_path, "reconstructed scene") if rec_scene_path.is_file() else None
        rec_scene = rec_scene_file if rec_scene_file is not None else _concatenate(list(reconstructions.values()))
        scene_rec = PreparedMesh.optional(rec_scene, what="reconstructed scene", **scene_settings)
        rec_background_path = run_dir / "background.ply"
        if rec_background_path.is_file():
            say("preparing the GT background (scene minus objects) and the background model's mesh")
            gt_background = background_gt_mesh(load_mesh(scene_path, "GT scene mesh"),
                                               [prepared[k].mesh for k in sorted(prepared)])
            if has_surface(gt_background):
                background_gt = PreparedMesh.from_mesh(gt_background, what="GT background", **scene_settings)
                background_rec = PreparedMesh.optional(load_mesh(rec_background_path, "reconstructed background"),
                                                       what="reconstructed background", **scene_settings)
    elif config.evaluate_scene:
        say("no scene_mesh in scene.json: scene-level metrics skipped")

    run_frames = run_config["dataset"].get("frames")
    oracle = SeenOracle(sequence, frame_stride=config.frame_stride, backend=config.backend,
                        max_frames=int(run_frames) if isinstance(run_frames, int) and run_frames > 0 else None)
    say(f"culling unseen GT and reconstructed points over {min(len(sequence), oracle.max_frames)} frames "
        f"(stride {config.frame_stride})")
    object_keys = list(prepared) + [("rec", k) for k in prepared_rec]
    object_queries = [prepared[k].visibility_queries() for k in prepared] + \
        [prepared_rec[k].visibility_queries() for k in prepared_rec]
    groups = [(object_queries, config.tau_object_m)]
    scene_meshes = [m for m in (scene_gt, scene_rec) if m is not None]
    if scene_gt is not None:
        groups.append(([m.visibility_queries() for m in scene_meshes], config.tau_scene_m))
    background_meshes = [m for m in (background_gt, background_rec) if m is not None]
    if background_gt is not None:
        groups.append(([m.visibility_queries() for m in background_meshes], config.tau_scene_m))
    masks = oracle.seen_groups(groups)
    frames_used = oracle.frames_used
    object_masks = dict(zip(object_keys, masks[0]))
    visibility = {k: prepared[k].split_visibility(object_masks[k]) for k in prepared}
    rec_visibility = {k: prepared_rec[k].split_visibility(object_masks[("rec", k)]) for k in prepared_rec}

    say("object metrics")
    per_object = {}
    for k, gt in prepared.items():
        info = gt_objects[k]
        metrics = all_metrics(prepared_rec.get(k), gt, gt_visibility=visibility[k],
                              rec_visibility=rec_visibility.get(k), thresholds_m=config.thresholds_m)
        per_object[k] = {"name": info.name, "category": info.category, "reconstructed": k in reconstructions,
                         "seen_gt_area_pct": _seen_area_pct(visibility[k]),
                         "seen_rec_area_pct": _seen_area_pct(rec_visibility[k]) if k in rec_visibility else None,
                         **metrics}
    object_mean = {protocol: {part: mean_metrics({k: m[protocol][part] for k, m in per_object.items()},
                                                 config.thresholds_m)
                              for part in ("seen", "whole")}
                   for protocol in PROTOCOLS}

    scene = None
    if scene_gt is not None:
        say("scene metrics")
        scene_visibility = [m.split_visibility(mask) for m, mask in zip(scene_meshes, masks[1])]
        scene_rec_visibility = scene_visibility[1] if scene_rec is not None else None
        scene = {"includes": "background + all objects", "scene_mesh_written": rec_scene_file is not None,
                 "seen_gt_area_pct": _seen_area_pct(scene_visibility[0]),
                 "seen_rec_area_pct": None if scene_rec is None else _seen_area_pct(scene_rec_visibility),
                 **all_metrics(scene_rec, scene_gt, gt_visibility=scene_visibility[0],
                               rec_visibility=scene_rec_visibility, thresholds_m=config.thresholds_m)}

    background = None
    if background_gt is not None:
        say("background metrics")
        background_visibility = [m.split_visibility(mask) for m, mask in zip(background_meshes, masks[-1])]
        background_rec_visibility = background_visibility[1] if background_rec is not None else None
        background = {"includes": "background model only (instance 0) vs GT scene minus GT objects",
                      "seen_gt_area_pct": _seen_area_pct(background_visibility[0]),
                      "seen_rec_area_pct": None if background_rec is None else _seen_area_pct(background_rec_visibility),
                      **all_metrics(background_rec, background_gt, gt_visibility=background_visibility[0],
                                    rec_visibility=background_rec_visibility, thresholds_m=config.thresholds_m)}

    return {
        "protocols": dict(PROTOCOLS),
        "parts": {"seen": "GT and reconstruction both culled to the parts seen in the input frames (ESLAM rule, "
                          "tau below)",
                  "whole": "whole GT meshes"},
        "units": {"acc_cm": "cm", "comp_cm": "cm", "cr_*_pct": "% of GT points"},
        "run": str(run_dir.resolve()),
        "method": run_config.get("method"),
        "seed": run_config.get("seed"),
        "gt_sequence": str(sequence_dir.resolve()),
        "config": {"thresholds_m": list(config.thresholds_m), "object_density_per_m2": config.object_density_per_m2,
                   "scene_density_per_m2": config.scene_density_per_m2, "tau_object_m": config.tau_object_m,
                   "tau_scene_m": config.tau_scene_m, "frame_stride": config.frame_stride,
                   "frames_used_for_culling": frames_used, "object_face_max_edge_m": config.object_face_max_edge_m,
                   "scene_face_max_edge_m": config.scene_face_max_edge_m, "seed": config.seed},
        "objects": {str(k): v for k, v in per_object.items()},
        "object_mean": object_mean,
        "scene": scene,
        "background": background,
        "evaluation_time_s": time.perf_counter() - started,
    }


def _seen_area_pct(visibility) -> float:
    return float(100.0 * np.mean(visibility.points)) if len(visibility.points) else 0.0
