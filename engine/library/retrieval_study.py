"""The experiment behind the default retrieval threshold: same object from new views vs look-alikes.

Each object gets a library descriptor averaged over `entry_views` rendered views (ray-cast by
default; any `MeshRendererFactory`, e.g. MuJoCo's from scenes/); each is then queried from
`query_views` other views (closer, lower, over a random background colour). Scores of a query
against its own entry are "same", against the other objects of its category "other". Callers pass
the objects (e.g. `scenes.assets.make_asset` results: engine must not import scenes).

`video_similarities` is the check against real queries: library descriptors of a generated scene's
objects against the crops of those objects in the scene's video frames.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from engine.library.descriptor import HandcraftedDescriptor
from engine.library.views import MeshRendererFactory, orbit_poses, raycast_mesh_renderer
from kernels.common.camera import Intrinsics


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


def _descriptors(category_mesh_uv_texture, config: StudyConfig, descriptor, index: int,
                 renderer_factory: MeshRendererFactory):
    _, mesh, uv, texture = category_mesh_uv_texture
    renderer = renderer_factory(mesh, uv, texture, (0.7, 0.7, 0.7), False)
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
    close = getattr(renderer, "close", None)
    if close is not None:
        close()
    return entry, queries


def retrieval_study(objects, config: StudyConfig = StudyConfig(), descriptor=None,
                    renderer_factory: MeshRendererFactory | None = None) -> dict:
    """objects: sequence of (category, trimesh, uv [V, 2], texture uint8). Returns per-category and
    overall score summaries, recall / false-acceptance per threshold, and rank-1 accuracy."""
    descriptor = descriptor or HandcraftedDescriptor()
    factory = renderer_factory or raycast_mesh_renderer
    described = [_descriptors(obj, config, descriptor, index, factory) for index, obj in enumerate(objects)]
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


def video_similarities(entry_descriptors: dict[int, np.ndarray], sequence, descriptor=None, frame_stride: int = 1,
                       skip_truncated: bool = True) -> dict[int, dict[int, np.ndarray]]:
    """Cosine similarities of library descriptors against the objects' crops in a video.

    entry_descriptors: instance id -> library descriptor of that object (e.g. an entry built from
    its canonical mesh); sequence: an `engine.datasets` Sequence whose instance masks name the same
    ids. Every `frame_stride`-th frame where an object's mask is describable (and, with
    `skip_truncated`, does not touch the image border: a cut-off object is another shape) becomes a
    query. Returns query instance -> entry instance -> [queries] scores; the diagonal is "same object".
    """
    descriptor = descriptor or HandcraftedDescriptor()
    if frame_stride < 1:
        raise ValueError(f"video_similarities: frame_stride must be >= 1, got {frame_stride}")
    min_pixels = getattr(getattr(descriptor, "config", None), "min_mask_pixels", 1)
    ids = sorted(entry_descriptors)
    scores: dict[int, dict[int, list[float]]] = {i: {j: [] for j in ids} for i in ids}
    for position in range(0, len(sequence), frame_stride):
        frame = sequence[position]
        for instance_id in ids:
            mask = frame.instance == instance_id
            if np.count_nonzero(mask) < min_pixels:
                continue
            if skip_truncated and (mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()):
                continue
            query = descriptor.describe(frame.rgb, mask)
            for entry_id in ids:
                scores[instance_id][entry_id].append(float(query @ entry_descriptors[entry_id]))
    return {i: {j: np.array(values) for j, values in row.items()} for i, row in scores.items()}
