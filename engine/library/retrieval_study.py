"""The experiment behind the default retrieval threshold: same object from new views vs look-alikes.

Each object gets a library descriptor averaged over `entry_views` ray-cast views; each is then
queried from `query_views` other views (closer, lower, over a random background colour). Scores
of a query against its own entry are "same", against the other objects of its category "other".
Callers pass the objects (e.g. `scenes.assets.make_asset` results: engine must not import scenes).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from engine.camera import Intrinsics
from engine.library.descriptor import HandcraftedDescriptor
from engine.library.views import RaycastRenderer, orbit_poses


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Views of the retrieval study."""

    entry_views: int = 8
    """Views averaged into each object's library descriptor."""
    query_views: int = 3
    """Query views per object."""
    entry_distance: float = 3.0
    """Camera distance of entry views, x the object's largest side."""
    query_distance: float = 2.2
    """Camera distance of query views, x the object's largest side."""
    thresholds: tuple[float, ...] = (0.8, 0.85, 0.88, 0.9, 0.92, 0.94)
    """Thresholds at which recall and false acceptance are reported."""
    seed: int = 0
    """Seed of view placement and query backgrounds."""


INTRINSICS = Intrinsics(320.0, 320.0, 159.5, 119.5, 320, 240)


def _descriptors(category_mesh_uv_texture, config: StudyConfig, descriptor, index: int):
    _, mesh, uv, texture = category_mesh_uv_texture
    renderer = RaycastRenderer()
    renderer.add(mesh, 1, uv=uv, texture=texture)
    lower, upper = mesh.bounds
    size, centre = float(np.max(upper - lower)), 0.5 * (lower + upper)
    rng = np.random.default_rng([config.seed, index])
    entry_views = [renderer.render(p, INTRINSICS)
                   for p in orbit_poses(centre, config.entry_distance * size, config.entry_views, rng)]
    entry = descriptor.describe_views([v.rgb for v in entry_views], [v.instance == 1 for v in entry_views])
    queries = []
    for pose in orbit_poses(centre, config.query_distance * size, config.query_views, rng, elevation_deg=(5, 45)):
        view = renderer.render(pose, INTRINSICS)
        rgb = view.rgb.copy()
        rgb[view.instance == 0] = rng.uniform(0, 1, 3)
        queries.append(descriptor.describe(rgb, view.instance == 1))
    return entry, queries


def retrieval_study(objects, config: StudyConfig = StudyConfig(), descriptor=None) -> dict:
    """objects: sequence of (category, trimesh, uv [V, 2], texture uint8). Returns per-category and
    overall score summaries, recall / false-acceptance per threshold, and rank-1 accuracy."""
    descriptor = descriptor or HandcraftedDescriptor()
    described = [_descriptors(obj, config, descriptor, index) for index, obj in enumerate(objects)]
    categories = [obj[0] for obj in objects]
    same, other, per_category, correct = [], [], {}, 0
    for i, (_, queries) in enumerate(described):
        rivals = [j for j, c in enumerate(categories) if c == categories[i]]
        for query in queries:
            scores = {j: float(query @ described[j][0]) for j in rivals}
            correct += max(scores, key=scores.get) == i
            bucket = per_category.setdefault(categories[i], ([], []))
            for j, score in scores.items():
                (same if j == i else other).append(score)
                bucket[0 if j == i else 1].append(score)
    same, other = np.array(same), np.array(other)
    return {
        "same": _summary(same), "other": _summary(other),
        "per_category": {c: {"same": _summary(np.array(s)), "other": _summary(np.array(o))}
                         for c, (s, o) in per_category.items()},
        "thresholds": {t: {"recall": float((same >= t).mean()),
                           "false_accept": float((other >= t).mean()) if other.size else float("nan")}
                       for t in config.thresholds},
        "rank1": correct / max(len(same), 1),
    }


def _summary(scores: np.ndarray) -> dict:
    if scores.size == 0:
        return {"count": 0}
    return {"count": int(scores.size), "min": float(scores.min()), "p5": float(np.percentile(scores, 5)),
            "median": float(np.median(scores)), "p95": float(np.percentile(scores, 95)), "max": float(scores.max())}
