"""Error-coloured meshes: where each reconstructed object is wrong, as vertex colours.

`eval/error_obj_<id>.ply` is the reconstructed object with every vertex coloured by its exact
distance to the GT surface (the accuracy error, `metrics.point_to_surface_distance`), through the
colour map `COLORMAP` from 0 to `scale_m` (clipped above). The GT meshes coloured the other way
(each GT vertex by its distance to the reconstruction: completion error; all `scale_m` when the
object was not reconstructed) go to the evaluation recording (`tools/evaluate.py --record`).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import trimesh
from matplotlib import colormaps

from kernels.common.atomic_io import write_with
from engine.datasets import open_sequence
from engine.evaluation.metrics import has_surface, point_to_surface_distance
from engine.evaluation.run import load_mesh, read_run_config, reconstructed_object_paths, resolve_sequence_dir

COLORMAP = "turbo"
DEFAULT_SCALE_M = 0.02
"""Top of the colour scale: 2 cm, the range in which object errors vary (the paper's thresholds
are 5 mm and 1 cm); larger distances take the top colour."""
LEGEND_STOPS = 5
GT_MAX_EDGE_M = 0.01
"""GT meshes are subdivided to edges no longer than this before their vertices are coloured: the
generator's GT is coarse (a table is 72 vertices), and vertex colours interpolate across a face."""


def error_colours(distances_m: np.ndarray, scale_m: float) -> np.ndarray:
    """uint8 RGBA [N, 4] of distances through COLORMAP over [0, scale_m], clipped."""
    fraction = np.clip(np.asarray(distances_m, np.float64) / scale_m, 0.0, 1.0)
    return np.rint(colormaps[COLORMAP](fraction) * 255).astype(np.uint8)


def coloured_copy(mesh: trimesh.Trimesh, distances_m: np.ndarray, scale_m: float) -> trimesh.Trimesh:
    return trimesh.Trimesh(vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces),
                           vertex_colors=error_colours(distances_m, scale_m), process=False)


@dataclasses.dataclass
class ObjectErrors:
    """One GT object and its reconstruction, both coloured by their distance to the other."""

    instance_id: int
    name: str
    gt: trimesh.Trimesh
    """GT mesh (subdivided to GT_MAX_EDGE_M), vertices coloured by distance to the reconstruction
    (completion error)."""
    reconstruction: trimesh.Trimesh | None
    """Reconstructed mesh, vertices coloured by distance to the GT (accuracy error); None if missing."""
    accuracy_m: np.ndarray | None
    """Distance of each reconstructed vertex to the GT surface, metres."""
    completion_m: np.ndarray
    """Distance of each GT vertex to the reconstructed surface, metres (inf when missing)."""


def object_errors(run_dir: str | Path, gt_dir: str | Path, scale_m: float = DEFAULT_SCALE_M) -> list[ObjectErrors]:
    """ObjectErrors of every GT object of the run's sequence (files found as evaluate_run finds them)."""
    if not scale_m > 0:
        raise ValueError(f"error colour scale must be a positive distance in metres, got {scale_m!r}")
    run_dir = Path(run_dir)
    sequence = open_sequence(resolve_sequence_dir(Path(gt_dir), read_run_config(run_dir)))
    reconstructed = reconstructed_object_paths(run_dir)
    results = []
    for info in sorted(sequence.objects, key=lambda o: o.instance_id):
        gt = load_mesh(Path(info.mesh), f"GT object {info.instance_id} ({info.name})")
        gt = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(gt.vertices, gt.faces, GT_MAX_EDGE_M, max_iter=20),
                             process=False)
        rec = None
        if info.instance_id in reconstructed:
            rec = load_mesh(reconstructed[info.instance_id], f"reconstructed object {info.instance_id}")
        if has_surface(rec):
            accuracy = point_to_surface_distance(gt, np.asarray(rec.vertices))
            completion = point_to_surface_distance(rec, np.asarray(gt.vertices))
            coloured_rec = coloured_copy(rec, accuracy, scale_m)
        else:
            accuracy, coloured_rec = None, None
            completion = np.full(len(gt.vertices), np.inf)
        results.append(ObjectErrors(info.instance_id, info.name, coloured_copy(gt, completion, scale_m), coloured_rec,
                                    accuracy, completion))
    return results


def write_error_meshes(errors: list[ObjectErrors], out_dir: str | Path) -> dict[int, Path]:
    """Write out_dir/error_obj_<id>.ply for every reconstructed object (atomically); returns the paths."""
    out_dir = Path(out_dir)
    paths = {}
    for item in errors:
        if item.reconstruction is None:
            continue
        path = out_dir / f"error_obj_{item.instance_id}.ply"
        write_with(path, lambda tmp, mesh=item.reconstruction: mesh.export(tmp, file_type="ply"))
        paths[item.instance_id] = path
    return paths


def error_mesh_summary(errors: list[ObjectErrors], paths: dict[int, Path], scale_m: float) -> dict:
    """The metrics.json entry `error_meshes`: scale, colour stops and per-object vertex statistics."""
    stops = np.linspace(0.0, scale_m, LEGEND_STOPS)
    colours = error_colours(stops, scale_m)
    objects = {}
    for item in errors:
        if item.accuracy_m is None:
            continue
        objects[str(item.instance_id)] = {
            "file": paths[item.instance_id].name if item.instance_id in paths else None, "name": item.name,
            "vertices": int(len(item.accuracy_m)), "median_cm": float(100 * np.median(item.accuracy_m)),
            "p90_cm": float(100 * np.percentile(item.accuracy_m, 90)),
            "beyond_scale_pct": float(100 * np.mean(item.accuracy_m > scale_m))}
    return {"colormap": COLORMAP, "scale_cm": 100 * scale_m,
            "stops": [{"cm": float(100 * d), "hex": "#%02x%02x%02x" % tuple(int(v) for v in c[:3])}
                      for d, c in zip(stops, colours)],
            "objects": objects}


def legend_markdown(summary: dict) -> str:
    """The colour-scale legend and per-object vertex errors, for metrics.md."""
    stops = summary["stops"]
    header = ("| distance to GT | " + " | ".join(f"{s['cm']:g} cm" for s in stops[:-1])
              + f" | ≥ {stops[-1]['cm']:g} cm |")
    colours = "| colour | " + " | ".join(f"`{s['hex']}`" for s in stops) + " |"
    lines = [f"**Error meshes** (`error_obj_<id>.ply`): each vertex of the reconstructed object coloured by its "
             f"distance to the GT surface, matplotlib colour map `{summary['colormap']}` from 0 (dark blue) to "
             f"{summary['scale_cm']:g} cm (dark red), clipped above.", "",
             header, "|" + "---|" * (len(stops) + 1), colours, "",
             "| object | vertices | median cm | 90th percentile cm | beyond the scale % |", "|---|---|---|---|---|"]
    for key, entry in sorted(summary["objects"].items(), key=lambda item: int(item[0])):
        lines.append(f"| {key} {entry['name']} | {entry['vertices']} | {entry['median_cm']:.2f} | "
                     f"{entry['p90_cm']:.2f} | {entry['beyond_scale_pct']:.1f} |")
    return "\n".join(lines) + "\n"
