"""Which library entry a newly seen object is, and where it stands: automatic or ground truth.

`AutoMatcher` (paper §3.2): describe the background-replaced crop of the object's mask, take the top
`top_k` entries of the object's category whose cosine similarity reaches the threshold, register
each (FPFH + RANSAC + point-to-plane ICP, validated by fitness and the Warp reprojection check) and
keep the best validated pose.

`GroundTruthMatcher` (the ablations' "GT retrieval & registration"): the entry built from the same
object — a mesh entry from its canonical mesh, a run entry from the same asset of the run's
dataset — at the pose the generator's ground truth implies.

Both return a `PriorMatch`, whatever the outcome, so the mapper can report every attempt.
"""
from __future__ import annotations

import dataclasses
import json
import time
import warnings
from pathlib import Path

import numpy as np

from engine import checkpoint as checkpoints
from kernels.common.camera import Intrinsics, check_rigid
from engine.datasets import DatasetError, read_scene_json
from engine.library.descriptor import HandcraftedDescriptor, retrieve
from engine.library.registration import ObjectView, register, score
from engine.library.store import LibraryEntry


@dataclasses.dataclass
class PriorMatch:
    """Outcome of one retrieval + registration attempt for one object."""

    instance_id: int
    frame_index: int
    success: bool
    """An entry was retrieved and a pose validated: the object is initialised from it."""
    reason: str
    """'' on success, else why not (no candidate, registration failed, …)."""
    entry_name: str | None = None
    """The chosen entry (success), or the best-scoring candidate (failure)."""
    similarity: float = float("nan")
    """Cosine similarity of the chosen entry's descriptor to the crop (NaN in GT mode)."""
    T_world_entry: np.ndarray | None = None
    """[4, 4] entry object frame -> world (success)."""
    fitness: float = float("nan")
    in_mask: float = float("nan")
    not_in_front: float = float("nan")
    candidates: list = dataclasses.field(default_factory=list)
    """(entry name, similarity) of every retrieved candidate, best first."""
    seconds: float = 0.0
    """Wall time of the attempt (descriptor + registrations)."""

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        out["T_world_entry"] = None if self.T_world_entry is None else np.asarray(self.T_world_entry).tolist()
        out["candidates"] = [[name, float(score)] for name, score in self.candidates]
        return out

    @classmethod
    def from_json(cls, data: dict) -> "PriorMatch":
        data = dict(data)
        if data.get("T_world_entry") is not None:
            data["T_world_entry"] = np.asarray(data["T_world_entry"], np.float64)
        data["candidates"] = [(str(name), float(score)) for name, score in data.get("candidates", [])]
        return cls(**data)


@dataclasses.dataclass
class ObjectObservation:
    """What one frame shows of one object: the inputs of retrieval and registration."""

    instance_id: int
    frame_index: int
    rgb: np.ndarray
    """float32 [H, W, 3] in [0, 1]."""
    depth: np.ndarray
    """float32 [H, W] planar metres, 0 = invalid."""
    mask: np.ndarray
    """bool [H, W]."""
    T_wc: np.ndarray
    intrinsics: Intrinsics
    category: str | None
    """Semantic category, or None when the dataset has no classes (then every entry is a candidate)."""


class AutoMatcher:
    """Descriptor retrieval, then registration of each candidate; the best validated pose wins."""

    def __init__(self, entries: list[LibraryEntry], prior_config, registration_config=None, descriptor=None,
                 device: str = "cpu"):
        """prior_config: `engine.config.PriorConfig` (retrieval thresholds, top_k); registration_config:
        default its `registration`; descriptor: default the handcrafted one of its `descriptor`;
        device: Warp device of the reprojection check."""
        self.entries = entries
        self.config = prior_config
        self.registration = registration_config or prior_config.registration
        self.descriptor = descriptor or HandcraftedDescriptor(prior_config.descriptor)
        self.kind = getattr(self.descriptor, "kind", None)
        self.device = device

    def match(self, observation: ObjectObservation) -> PriorMatch:
        start = time.perf_counter()
        result = PriorMatch(observation.instance_id, observation.frame_index, False, "")
        try:
            query = self.descriptor.describe(observation.rgb, observation.mask)
        except ValueError as error:  # mask too small for a crop: retry at a later growth
            result.reason = f"no descriptor ({error})"
            result.seconds = time.perf_counter() - start
            return result
        mask = observation.mask
        truncated = bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())
        threshold = self.config.truncated_similarity_threshold if truncated else self.config.similarity_threshold
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # entries of another descriptor kind are skipped, by design
            candidates = retrieve(query, self.entries, observation.category, top_k=self.config.top_k,
                                  threshold=threshold, kind=self.kind)
        result.candidates = [(entry.name, score) for entry, score in candidates]
        if not candidates:
            result.reason = (f"no {observation.category or 'library'} entry reaches similarity {threshold}"
                             f"{' (mask cut by the image border)' if truncated else ''}")
            result.seconds = time.perf_counter() - start
            return result
        view = ObjectView(depth=observation.depth, mask=observation.mask, T_wc=observation.T_wc,
                          intrinsics=observation.intrinsics)
        best = None
        for entry, similarity in candidates:
            registration = register(entry, view, self.registration, device=self.device)
            if best is None or score(registration) > score(best[2]):
                best = (entry, similarity, registration)
        entry, similarity, registration = best
        result.entry_name, result.similarity = entry.name, float(similarity)
        result.fitness, result.in_mask = registration.fitness, registration.in_mask
        result.not_in_front = registration.not_in_front
        if registration.success:
            result.success, result.T_world_entry = True, registration.T_world_object
        else:
            result.reason = "registration failed: " + "; ".join(registration.reasons)
        result.seconds = time.perf_counter() - start
        return result


def _same_file(a, b) -> bool:
    """Equal paths up to the extension (a textured OBJ and its PLY twin name one canonical mesh)."""
    return Path(a).resolve().with_suffix("") == Path(b).resolve().with_suffix("")


class GroundTruthMatcher:
    """Entry and pose from the dataset's ground truth (scene.json objects with canonical meshes)."""

    def __init__(self, entries: list[LibraryEntry], objects):
        self.objects = {info.instance_id: info for info in objects}
        self._run_sources: dict[str, dict] = {}
        self.entries = entries

    def match(self, observation: ObjectObservation) -> PriorMatch:
        start = time.perf_counter()
        result = PriorMatch(observation.instance_id, observation.frame_index, False, "")
        info = self.objects.get(observation.instance_id)
        expected = self.expected(observation.instance_id)
        if info is None:
            result.reason = "no ground truth for this instance in scene.json"
        elif expected is None:
            result.reason = f"no library entry was built from object {info.name!r}"
        else:
            result.success, result.entry_name, result.T_world_entry = True, expected[0].name, expected[1]
        result.seconds = time.perf_counter() - start
        return result

    def expected(self, instance_id: int) -> tuple[LibraryEntry, np.ndarray] | None:
        """(entry, T_world_entry) the ground truth pairs with `instance_id`, or None."""
        info = self.objects.get(int(instance_id))
        if info is None:
            return None
        for entry in self.entries:
            T_world_entry = self._pose(entry, info)
            if T_world_entry is not None:
                return entry, T_world_entry
        return None

    def _pose(self, entry: LibraryEntry, info) -> np.ndarray | None:
        provenance = entry.provenance
        if provenance.source == "mesh":
            if info.canonical_mesh is not None and _same_file(provenance.mesh_path, info.canonical_mesh):
                return check_rigid(info.T_world_object, f"scene.json T_world_object of {info.name}")
            return None
        source = self._run_source(provenance.run_folder)
        then = source["objects"].get(provenance.instance_id)
        if then is None or then.name != info.name:
            return None
        T_object_world_then = source["record_frames"].get(provenance.instance_id, np.eye(4))
        # entry frame -> old world -> old object pose -> current object pose -> world
        return info.T_world_object @ np.linalg.inv(then.T_world_object) @ np.linalg.inv(T_object_world_then)

    def _run_source(self, run_folder: str) -> dict:
        """GT objects of a run's dataset and the world -> object frames of its records (cached)."""
        if run_folder in self._run_sources:
            return self._run_sources[run_folder]
        source = {"objects": {}, "record_frames": {}}
        folder = Path(run_folder)
        try:
            resolved = json.loads((folder / "config.json").read_text())
            scene_json = Path(resolved["dataset"]["path"]) / "scene.json"
            source["objects"] = {o.instance_id: o for o in read_scene_json(scene_json).objects}
            _, header = checkpoints.load(folder / "checkpoint.npz")
            for data in header["mapper"]["records"]:
                frame = np.eye(4)
                frame[:3, :3], frame[:3, 3] = data["rotation"], data["translation"]
                source["record_frames"][int(data["instance_id"])] = frame
        except (OSError, KeyError, json.JSONDecodeError, DatasetError, checkpoints.CheckpointError) as error:
            warnings.warn(f"{folder}: cannot read the source run's ground truth ({error}); its entries cannot "
                          f"be matched in GT mode")
        self._run_sources[run_folder] = source
        return source


def pose_error(entry: LibraryEntry, T_estimate: np.ndarray, T_true: np.ndarray) -> dict:
    """How far an estimated entry pose is from the true one: rotation (degrees), translation of the
    cloud centre (metres) and ADD-S (metres: mean distance from each estimated cloud point to the
    nearest true one, which forgives the symmetries of bowls and bottles)."""
    from scipy.spatial import cKDTree

    points = np.asarray(entry.points, np.float64)
    estimate = points @ T_estimate[:3, :3].T + T_estimate[:3, 3]
    truth = points @ T_true[:3, :3].T + T_true[:3, 3]
    relative = T_estimate[:3, :3].T @ T_true[:3, :3]
    angle = float(np.degrees(np.arccos(np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0))))
    distances, _ = cKDTree(truth).query(estimate)
    return {"rotation_deg": angle, "centre_m": float(np.linalg.norm(estimate.mean(axis=0) - truth.mean(axis=0))),
            "add_s_m": float(np.mean(distances))}


def judge_match(entry_name: str | None, T_world_entry, expected, entries_by_name: dict) -> tuple[bool, dict | None]:
    """(right entry?, pose_error or None) of an automatic match against the ground truth's
    `GroundTruthMatcher.expected(...)` pair (None: the library has no entry of this object).
    entry_name None = nothing was initialised."""
    if entry_name is None or expected is None or entry_name != expected[0].name:
        return False, None
    return True, pose_error(entries_by_name[entry_name], np.asarray(T_world_entry, np.float64), expected[1])
