"""Object priors inside the mapper: retrieve, register, initialise and synthesise keyframes.

`ObjectPriors` is owned by the `Mapper` when `config.priors.library` names a library. Each frame,
objects that were just created, whose box grew, whose mask grew well past the view of their
last attempt or whose last attempt is old (and that have no prior yet, up to `max_attempts` tries
each) queue for an attempt; at most `attempts_per_frame` of them are matched
per frame, with that frame's view (budgeted, so a frame stalls by a bounded number of
registrations; README, Object library, has the measured stall). On success the object:

1. takes the entry's frame (x_object = T_entry_world x_world): its record and its voxel cloud's
   box are re-expressed in it, and its box becomes the union of the observed box and the entry's;
2. takes the entry's grids and MLPs (resampled from the entry's cube into that box, exactly when
   they coincide), MLPs frozen (grids too with `freeze_grids`), in the size class of the entry's
   layout, then moved up to the class the box needs (engine/size_classes.py);
3. gets synthetic keyframes: the retrieved model rendered (24 uniform samples per ray over the
   box, the render kernel's setting) at up to `synthesis_views` of the entry's stored keyframe
   poses, colour/depth/mask, in the object's projected box. They are stored once in the frame
   store and a `synthesis_fraction` share of the object's keyframes (and so of its rays) comes
   from them at every step. The paper renders the frozen copy's rays at each step; a frozen model
   renders the same pixels every time, so rendering them once is the same supervision at a
   fraction of the cost.
"""
from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from kernels.common.camera import nearest_rigid, project
from engine.library.descriptor import HandcraftedDescriptor
from engine.library.matching import AutoMatcher, GroundTruthMatcher, ObjectObservation, PriorMatch
from engine.library.model_views import render_model
from engine.library.store import Library, LibraryError
from engine.objects import box_corners, box_in_cube
from kernels.spec import ModelSpec


@dataclasses.dataclass
class PriorStatus:
    """Per object: every attempt made and the outcome."""

    attempts: list = dataclasses.field(default_factory=list)
    """PriorMatch of each attempt, in order."""
    queued: bool = False
    attempted_pixels: int = 0
    """Mask pixels of the view of the last attempt."""
    attempted_frame: int = -1
    """Frame of the last attempt."""

    @property
    def matched(self) -> PriorMatch | None:
        return next((a for a in self.attempts if a.success), None)


def load_entries(library_path: str, specs) -> list:
    """Entries of the library whose model layout fits one of `specs` (a ModelSpec, or the mapper's
    size classes); corrupt or incompatible ones are skipped with a warning naming them."""
    specs = (specs,) if isinstance(specs, ModelSpec) else tuple(specs)
    library = Library(library_path, create=False)
    entries = []
    for entry in library.load_all():
        try:
            size_class_of_entry(entry, specs)
        except LibraryError as error:
            warnings.warn(f"{library_path}: {error}; entry skipped")
            continue
        entries.append(entry)
    if not entries:
        warnings.warn(f"{library_path}: no usable library entry; every object starts from scratch")
    return entries


def size_class_of_entry(entry, specs: tuple) -> int:
    """The size class whose layout the entry's model has, or a LibraryError naming the mismatch
    (an entry of another layout is not resampled into a class: it is skipped)."""
    errors = []
    for size_class, spec in enumerate(specs):
        try:
            entry.model.check_compatible(spec, f"library entry {entry.name!r}")
            return size_class
        except LibraryError as error:
            errors.append(error)
    if len(specs) == 1:
        raise errors[0]
    raise LibraryError(f"{errors[0]}, nor those of the larger size classes "
                       f"({', '.join(str(list(spec.resolutions)) for spec in specs[1:])})")


class ObjectPriors:
    """Retrieval, registration and adoption of library priors for the mapper's objects."""

    def __init__(self, config, entries: list, intrinsics, class_names: dict | None = None,
                 ground_truth=None, warp_device: str = "cpu"):
        """config: `engine.config.PriorConfig` (its descriptor and registration sections drive 'auto' mode)."""
        self.config = config
        self.entries = {entry.name: entry for entry in entries}
        self.intrinsics = intrinsics
        self.class_names = dict(class_names or {})
        if config.mode == "gt":
            if not ground_truth:
                raise LibraryError("priors.mode 'gt' needs the dataset's ground truth (scene.json objects); "
                                   "this dataset has none")
            self.matcher = GroundTruthMatcher(entries, ground_truth)
        else:
            self.matcher = AutoMatcher(entries, config, config.registration, HandcraftedDescriptor(config.descriptor),
                                       device=warp_device)
        self.status: dict[int, PriorStatus] = {}
        self.queue: list[int] = []

    # ------------------------------------------------------------------ scheduling
    def request(self, instance_ids, frame_index: int, pixel_counts: dict | None = None) -> None:
        """Queue objects that appeared or grew, whose mask now has `retry_pixel_factor` times the
        pixels of their last attempt's view, or whose last attempt is `retry_interval_frames` old
        (a box that held the whole object from the first frame never grows), and that still have
        attempts left."""
        instance_ids = [int(i) for i in instance_ids]
        for instance_id, pixels in (pixel_counts or {}).items():
            status = self.status.get(int(instance_id))
            if status is not None and status.attempts and (
                    pixels >= self.config.retry_pixel_factor * status.attempted_pixels
                    or frame_index - status.attempted_frame >= self.config.retry_interval_frames):
                instance_ids.append(int(instance_id))
        for instance_id in instance_ids:
            status = self.status.setdefault(int(instance_id), PriorStatus())
            if status.matched is None and not status.queued and len(status.attempts) < self.config.max_attempts:
                status.queued = True
                self.queue.append(int(instance_id))

    def due(self, visible: set) -> list[int]:
        """Queued objects to attempt this frame (in view now), at most `attempts_per_frame`."""
        chosen = [i for i in self.queue if i in visible][: self.config.attempts_per_frame]
        for instance_id in chosen:
            self.queue.remove(instance_id)
            self.status[instance_id].queued = False
        return chosen

    def category_of(self, instance_id: int, semantic: np.ndarray | None, mask: np.ndarray) -> str | None:
        if semantic is None or not self.class_names:
            return None
        classes, counts = np.unique(semantic[mask], return_counts=True)
        return self.class_names.get(int(classes[np.argmax(counts)])) if len(classes) else None

    def attempt(self, instance_id: int, frame_index: int, rgb, depth, instance, semantic, T_wc) -> PriorMatch:
        mask = instance == instance_id
        observation = ObjectObservation(instance_id, frame_index, np.asarray(rgb, np.float32), depth, mask, T_wc,
                                        self.intrinsics, self.category_of(instance_id, semantic, mask))
        match = self.matcher.match(observation)
        status = self.status.setdefault(instance_id, PriorStatus())
        status.attempts.append(match)
        status.attempted_pixels, status.attempted_frame = int(np.count_nonzero(mask)), int(frame_index)
        return match

    # ------------------------------------------------------------------ synthesis
    def synthetic_views(self, kernels, models, slot: int, entry, T_world_entry: np.ndarray, instance_id: int):
        """[(rgb uint8 [H, W, 3], depth, instance, T_wc, box)] rendered from model row `slot`
        (the entry's parameters) at the entry's keyframe poses, in the object's projected box."""
        poses = entry.keyframe_poses
        count = min(self.config.synthesis_views, len(poses))
        chosen = np.unique(np.round(np.linspace(0, len(poses) - 1, count)).astype(int)) if count else []
        corners_world = box_corners(entry.box_lower, entry.box_upper) @ T_world_entry[:3, :3].T + T_world_entry[:3, 3]
        box = box_in_cube(entry.model.object_to_cube, entry.box_lower, entry.box_upper)
        width, height = self.intrinsics.width, self.intrinsics.height
        views = []
        for index in chosen:
            T_wc = nearest_rigid(T_world_entry @ poses[index])
            uv, z = project(corners_world, self.intrinsics, T_wc)
            if np.any(z <= 0):
                continue  # the camera sits inside the box: no bounded window to render
            u0, v0 = np.maximum(np.floor(uv.min(axis=0)).astype(int), 0)
            u1, v1 = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + 1, (width, height))
            if u1 - u0 < 2 or v1 - v0 < 2:
                continue
            colour, depth, seen = render_model(kernels, models, slot, T_wc, self.intrinsics,
                                               self.config.synthesis_min_opacity, window=(u0, v0, u1, v1),
                                               box_cube=box)
            if not seen.any():
                continue
            rgb_full = np.zeros((height, width, 3), np.uint8)
            depth_full = np.zeros((height, width), np.float32)
            instance_full = np.zeros((height, width), np.int32)
            rgb_full[v0:v1, u0:u1] = np.clip(np.rint(colour * 255.0), 0, 255).astype(np.uint8)
            depth_full[v0:v1, u0:u1] = depth
            instance_full[v0:v1, u0:u1] = np.where(seen, instance_id, 0)
            views.append((rgb_full, depth_full, instance_full, T_wc, (int(u0), int(v0), int(u1), int(v1))))
        return views

    # ------------------------------------------------------------------ reporting and state
    def report(self) -> dict:
        """instance id -> {retrieved, registered, entry, attempts: [...]} for priors.json."""
        out = {}
        for instance_id, status in sorted(self.status.items()):
            matched = status.matched
            out[str(instance_id)] = {
                "retrieved": any(a.candidates or (a.success and a.entry_name) for a in status.attempts),
                "registered": matched is not None,
                "entry": None if matched is None else matched.entry_name,
                "attempts": [a.to_json() for a in status.attempts],
            }
        return out

    def state(self) -> dict:
        return {"status": {str(k): {"attempts": [a.to_json() for a in s.attempts],
                                    "attempted_pixels": s.attempted_pixels, "attempted_frame": s.attempted_frame}
                           for k, s in self.status.items()},
                "queue": list(self.queue)}

    def load_state(self, state: dict) -> None:
        self.queue = [int(i) for i in state.get("queue", [])]
        self.status = {int(k): PriorStatus([PriorMatch.from_json(a) for a in saved["attempts"]], int(k) in self.queue,
                                           int(saved["attempted_pixels"]), int(saved["attempted_frame"]))
                       for k, saved in state.get("status", {}).items()}

