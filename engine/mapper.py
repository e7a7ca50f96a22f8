"""The online object-level mapper: `Mapper.step(frame)` advances every object model by one frame.

Per frame (paper §3.1 and supplementary):
  1. optional depth/mask clean-up (noisy data);
  2. Warp: masked depth -> per-object voxel clouds and boxes; objects whose mask reaches
     `min_mask_pixels` are created, objects whose box grew get their grids resampled into the
     new box (or re-initialised, for the ablation);
  3. the frame is stored once on the device and registered as a keyframe for the objects whose
     turn it is (vMAP policy);
  4. `steps_per_frame` optimisation steps of all objects at once: one sampler launch, one
     training launch and one AdamW launch per model group, whatever the number of objects.
Objects are grouped by size class (engine/size_classes.py: grids of more vertices for larger boxes,
one group per class in use); an object whose box grows past its class moves to the next one, its
grids resampled into the larger layout, its MLPs and their optimiser state kept.
The background (instance 0) is a second model (a larger grid, or vMAP's positional-encoding MLP:
`background.model`) with its own keyframe rate and ray budget, trained by the same kernels.
"""
import time

import numpy as np

from engine.config import MapperConfig
from engine.keyframes import FrameStore, KeyframeBuffers, enlarged_boxes
from engine.library.store import LibraryError
from engine.budget import step_plan
from engine.depth_refinement import DepthEvidence
from engine.meshing import Extraction, FreeSpaceEvidence, extract, extract_mesh
from engine.methods.base import Capabilities, MethodError, StepReport, register_method
from engine.object_report import OBJECTS_REPORT, Sighting, object_status, record_sightings
from engine.objects import ObjectRecord, box_corners, box_in_cube, cube_transform
from engine.preprocess import background_by_class, clean_frame
from engine.priors import ObjectPriors, load_entries, size_class_of_entry
from engine.size_classes import class_state_key, size_class_for
from engine.support import SupportEvidence, support_height
from engine.symmetry import MirrorEvidence, ObservedSpace, SymmetrySearch, find_mirror_planes
from engine.training import ModelGroup, RayDraw, sync
from kernels.common.camera import nearest_rigid
from kernels.host.pointcloud import label_consistent
from kernels.taichi.resample import resample_grids, transfer_objects
from kernels.warp.pointcloud import ObjectClouds

BACKGROUND_ID = 0
INITIAL_OBJECT_CAPACITY = 8
"""Object model rows allocated up front in the smallest size class (grown on demand)."""
INITIAL_LARGE_CLASS_CAPACITY = 2
"""Rows allocated up front in a larger size class (few objects are large, and a row is big)."""
FRESH_VERTEX_SALT, PRIOR_RESAMPLE_SALT, CLASS_CHANGE_SALT = 1, 2, 3
"""Salts of `Mapper._frame_seed`: new grid vertices of a grown box, of a prior resampled into its box,
of an object moved to a larger size class."""
SIZE_CLASS_SALT = 100
"""Salt of the initial models of size class c > 0: SIZE_CLASS_SALT + c (class 0 keeps salt 0)."""


class Mapper:
    """Online mapper over a batched state of all objects; see the module docstring. Implements the
    method protocol of `engine.methods.base` (method 'ours')."""

    capabilities = Capabilities(resume=True, mesh_snapshots=True)

    def __init__(self, config: MapperConfig, intrinsics, height: int, width: int, warp_device: str = "cpu",
                 class_names: dict | None = None, ground_truth=None, library_entries: list | None = None,
                 background_classes=()):
        """class_names: class id -> category (retrieval compares entries of the object's category);
        background_classes: class ids whose instances are background (as the TSDF baseline treats them);
        ground_truth: the dataset's scene.json objects (priors.mode 'gt'); library_entries: the
        library's entries (default: loaded from config.priors.library)."""
        self.config = config
        self.intrinsics = intrinsics
        self.height, self.width = height, width
        self.background_classes = frozenset(int(c) for c in background_classes)
        sampling = config.sampling
        self.class_specs = config.model.class_specs(sampling.samples_per_ray)
        spec = self.class_specs[0]
        self.object_groups: dict[int, ModelGroup] = {}
        """Size class -> its models (created on first use)."""
        self.background_group = None
        if config.background.enabled:
            # A larger grid model, or vMAP's positional-encoding MLP (background.model).
            self.background_group = ModelGroup(config.background.spec(spec), config.dtype, config.background.rays,
                                               capacity=1)
        self.clouds = ObjectClouds(config.objects.cloud(), device=warp_device)
        # The background reuses the object-cloud kernels: its pixels become "instance 1" of a
        # second, coarser cloud, so its box grows by the same rule.
        self.background_clouds = ObjectClouds(config.background.cloud(config.objects), device=warp_device,
                                              initial_objects=1)
        self.store = FrameStore(height, width)
        self.keyframes = KeyframeBuffers(self.store, config.keyframes, seed=config.seed)
        self.records: dict[int, ObjectRecord] = {}
        self.background_record: ObjectRecord | None = None
        self.frames_seen = 0
        self.step_count = 0
        self.kernel_loss = config.loss.kernel()
        self.adamw = config.optim.adamw()
        self._skipped_reported: set[int] = set()
        self.sightings: dict[int, Sighting] = {}
        self.object_names = {int(info.instance_id): info.name for info in ground_truth or ()}
        self._extractions: dict = {}
        self.priors = None
        if config.priors.library or library_entries is not None:
            entries = library_entries if library_entries is not None else \
                load_entries(config.priors.library, self.class_specs)
            self.priors = ObjectPriors(config.priors, entries, intrinsics, class_names, ground_truth, warp_device)
            self.keyframes.synthetic_fraction = config.priors.synthesis_fraction if \
                config.priors.keyframe_synthesis else 0.0

    # ------------------------------------------------------------------ lifecycle
    def _frame_seed(self, frame_index: int, salt: int = 0) -> int:
        """Seed of the random draws made at one frame (initial models, fresh grid vertices)."""
        return int(np.random.SeedSequence([self.config.seed, frame_index, salt]).generate_state(1)[0])

    def class_group(self, size_class: int) -> ModelGroup:
        """The models of size class `size_class` (created on first use: unused classes cost nothing)."""
        if size_class not in self.object_groups:
            capacity = INITIAL_OBJECT_CAPACITY if size_class == 0 else INITIAL_LARGE_CLASS_CAPACITY
            self.object_groups[size_class] = ModelGroup(self.class_specs[size_class], self.config.dtype,
                                                        self.config.sampling.rays_per_object, capacity=capacity)
        return self.object_groups[size_class]

    def group_of(self, record: ObjectRecord) -> ModelGroup:
        """The model group holding `record`'s parameters (row `record.slot`)."""
        if record is self.background_record:
            return self.background_group
        return self.class_group(record.size_class)

    def _free_slot(self, size_class: int) -> int:
        """The lowest row of size class `size_class` no object holds, its capacity grown to hold it."""
        taken = {record.slot for record in self.records.values() if record.size_class == size_class}
        slot = next(row for row in range(len(taken) + 1) if row not in taken)
        models = self.class_group(size_class).models
        if slot >= models.capacity:
            models.grow(slot + 1)
        return slot

    def _size_class(self, lower, upper, current: int = 0) -> int:
        return size_class_for(self.class_specs, lower, upper, self.config.model.finest_cell_m, current)

    def _grow(self, records: list, boxes: list, frame_index: int) -> None:
        """Move `records` to new (lower, upper) boxes and resample their grids, batched per size
        class; an object whose new box is past its class moves up (`_change_class`)."""
        staying: dict[int, list] = {}
        moving: dict[tuple[int, int], list] = {}
        for record, (lower, upper) in zip(records, boxes):
            record.lower = np.asarray(lower, np.float64)
            record.upper = np.asarray(upper, np.float64)
            record.growths += 1
            if record is self.background_record:
                staying.setdefault(-1, []).append(record)
                continue
            target = record.size_class
            if not self.config.objects.reinitialise_on_growth:
                target = self._size_class(record.lower, record.upper, record.size_class)
            if target == record.size_class:
                staying.setdefault(record.size_class, []).append(record)
            else:
                moving.setdefault((record.size_class, target), []).append(record)
        seed = self._frame_seed(frame_index, salt=FRESH_VERTEX_SALT)
        for group_records in staying.values():
            resample_grids(self.group_of(group_records[0]).models, [record.slot for record in group_records],
                           np.stack([record.world_to_cube() for record in group_records]), seed=seed,
                           reinitialise=self.config.objects.reinitialise_on_growth)
        for (_, target), group_records in moving.items():
            self._change_class(group_records, target, frame_index)

    def _change_class(self, records: list, target: int, frame_index: int) -> None:
        """Move `records` (one size class) to size class `target` in one batch: grids resampled from
        their current transforms into `record.world_to_cube()` at the target's resolutions, MLPs and
        their AdamW moments carried, grid moments restarted (engine/size_classes.py says why)."""
        source = self.class_group(records[0].size_class).models
        old_slots = [record.slot for record in records]
        new_slots = []
        for record in records:
            # Allocated one by one, so each record's new row is taken before the next is chosen;
            # its old row is freed for later objects of its old class.
            new_slots.append(self._free_slot(target))
            record.size_class, record.slot = target, new_slots[-1]
        transfer_objects(source, old_slots, self.class_group(target).models, new_slots,
                         np.stack([record.world_to_cube() for record in records]),
                         seed=self._frame_seed(frame_index, salt=CLASS_CHANGE_SALT))

    def _update_boxes(self, clouds: ObjectClouds, ids, frame_index: int, background: bool):
        """Create objects that got their first box and resample those whose box grew (batched per
        model group)."""
        created, grown, grown_boxes = [], [], []
        if len(ids) == 0:
            return [], []
        boxes = clouds.boxes()
        row_of = {int(i): row for row, i in enumerate(boxes.instance_ids)}
        for instance_id in ids:
            row = row_of[int(instance_id)]
            if not boxes.has_box[row]:
                continue
            lower, upper = boxes.lower[row].copy(), boxes.upper[row].copy()
            instance_id = BACKGROUND_ID if background else int(instance_id)
            existing = self.background_record if background else self.records.get(instance_id)
            if existing is not None:
                lower, upper = existing.box_with_prior(lower, upper)
                if not (np.allclose(lower, existing.lower) and np.allclose(upper, existing.upper)):
                    grown.append(existing)
                    grown_boxes.append((lower, upper))
                continue
            record = ObjectRecord(instance_id=instance_id, slot=0, created_frame=frame_index, lower=lower,
                                  upper=upper)
            if background:
                self.background_record = record
            else:
                record.size_class = self._size_class(lower, upper)
                record.slot = self._free_slot(record.size_class)
                self.records[instance_id] = record
            created.append(record)
        by_group: dict[int, list] = {}
        for record in created:
            by_group.setdefault(-1 if background else record.size_class, []).append(record)
        for size_class, group_records in by_group.items():
            group = self.group_of(group_records[0])
            slots = [record.slot for record in group_records]
            salt = 0 if size_class <= 0 else SIZE_CLASS_SALT + size_class
            group.models.initialise(slots, seed=self._frame_seed(frame_index, salt=salt))
            group.models.set_transforms(slots, np.stack([record.world_to_cube() for record in group_records]))
        self._grow(grown, grown_boxes, frame_index)
        return [record.instance_id for record in created], [record.instance_id for record in grown]

    # ------------------------------------------------------------------ library priors
    def _match_priors(self, frame_index: int, frame, depth, instance, changed: list, visible: list,
                      pixel_counts: dict) -> list:
        """Queue new and grown objects, attempt this frame's share, adopt every validated match."""
        self.priors.request(changed, frame_index, pixel_counts)
        matches = []
        for instance_id in self.priors.due(set(visible)):
            match = self.priors.attempt(instance_id, frame_index, frame.rgb, depth, instance,
                                        getattr(frame, "semantic", None), frame.T_wc)
            if match.success:
                self._adopt_prior(self.records[instance_id], self.priors.entries[match.entry_name],
                                  match.T_world_entry, frame_index)
            matches.append(match)
        return matches

    def _adopt_prior(self, record: ObjectRecord, entry, T_world_entry: np.ndarray, frame_index: int) -> None:
        """Initialise `record` from a library entry placed at T_world_entry (module engine.priors).

        The entry's model goes into the size class of its own layout (the object takes a fresh
        row there if that is another class), then moves up if the object's box needs a larger class."""
        entry_class = size_class_of_entry(entry, self.class_specs)
        if entry_class != record.size_class:
            # The entry overwrites all of the object's model: a fresh row of the entry's class, no
            # transfer (slot -1 while the row is chosen, so the old class's row is not counted).
            record.size_class, record.slot = entry_class, -1
            record.slot = self._free_slot(entry_class)
        group, priors = self.group_of(record), self.config.priors
        models = group.models
        T_entry_world = np.linalg.inv(T_world_entry)
        record.rotation, record.translation = T_entry_world[:3, :3].copy(), T_entry_world[:3, 3].copy()
        self.clouds.set_object_frame(record.instance_id, record.rotation, record.translation)
        boxes = self.clouds.boxes()
        row = int(np.flatnonzero(boxes.instance_ids == record.instance_id)[0])
        record.prior_entry = entry.name
        record.prior_lower, record.prior_upper = entry.box_lower.copy(), entry.box_upper.copy()
        if boxes.has_box[row]:
            record.lower, record.upper = record.box_with_prior(boxes.lower[row], boxes.upper[row])
        else:
            record.lower, record.upper = entry.box_lower.copy(), entry.box_upper.copy()
        entry_to_cube = entry.world_to_cube(T_world_entry)
        models.set_object(record.slot, entry.model.object_values(entry_to_cube))
        if priors.keyframe_synthesis:
            for rgb, depth, instance, T_wc, box in self.priors.synthetic_views(
                    group.kernels, models, record.slot, entry, T_world_entry, record.instance_id):
                slot = self.store.add(-1, rgb, depth, instance, T_wc)
                self.keyframes.add_synthetic(record.instance_id, slot, box)
        target = record.world_to_cube()
        if not np.allclose(target, entry_to_cube, atol=1e-9):
            resample_grids(models, [record.slot], target[None],
                           seed=self._frame_seed(frame_index, salt=PRIOR_RESAMPLE_SALT), reinitialise=False)
        models.set_frozen(record.slot, grids=priors.freeze_grids, mlps=priors.freeze_mlps)
        target_class = self._size_class(record.lower, record.upper, record.size_class)
        if target_class != record.size_class:
            self._change_class([record], target_class, frame_index)
        record.loss_history = []
        record.paused = False

    # ------------------------------------------------------------------ one frame
    def step(self, frame) -> StepReport:
        config = self.config
        frame_index = self.frames_seen
        timings = {}
        start = time.perf_counter()
        instance = background_by_class(np.asarray(frame.instance, np.int32), getattr(frame, "semantic", None),
                                       self.background_classes)
        depth, instance = clean_frame(np.asarray(frame.depth, np.float32), instance, config.preprocess)
        rgb_u8 = np.clip(np.rint(np.asarray(frame.rgb, np.float32) * 255.0), 0, 255).astype(np.uint8)
        timings["data"] = (time.perf_counter() - start) * 1e3

        start = time.perf_counter()
        report = self.clouds.integrate(depth, instance, self.intrinsics, frame.T_wc)
        record_sightings(self.sightings, frame_index, report.pixel_counts, config.objects)
        created, grew = self._update_boxes(self.clouds, report.grew, frame_index, False)
        counted = set(int(i) for i in report.counted)
        skipped = {int(i): int(n) for i, n in report.pixel_counts.items()
                   if n < config.objects.min_mask_pixels and int(i) not in self.records and int(i) not in counted}
        background_ids = []
        if self.background_group is not None:
            background_mask = ((instance == BACKGROUND_ID) & (depth > 0)).astype(np.int32)
            background_report = self.background_clouds.integrate(depth, background_mask, self.intrinsics, frame.T_wc)
            bg_created, bg_grew = self._update_boxes(self.background_clouds, background_report.grew, frame_index,
                                                     True)
            created += bg_created
            grew += bg_grew
            if self.background_record is not None and background_mask.any():
                background_ids = [BACKGROUND_ID]
        visible = [int(i) for i in report.counted if int(i) in self.records]
        for instance_id in visible:
            self.records[instance_id].last_seen_frame = frame_index
        sync()
        timings["warp"] = (time.perf_counter() - start) * 1e3

        matches = []
        if self.priors is not None:
            start = time.perf_counter()
            matches = self._match_priors(frame_index, frame, depth, instance,
                                         [i for i in created + grew if i != BACKGROUND_ID], visible,
                                         {int(i): int(n) for i, n in report.pixel_counts.items()})
            timings["priors"] = (time.perf_counter() - start) * 1e3

        start = time.perf_counter()
        slot = self.store.add(frame_index, rgb_u8, depth, instance, frame.T_wc)
        boxes2d = enlarged_boxes(instance, visible + background_ids, config.sampling)
        self.keyframes.add_frame(frame_index, slot, boxes2d)
        losses = {}
        plan = step_plan(sorted(self.records.values(), key=lambda r: (r.size_class, r.slot)), frame_index,
                         config.optim)
        for step, records in enumerate(plan):
            # An object's loss of the frame is that of its last step. Uniform steps end together,
            # so only the last is read (reading waits for the device); by need, every step is.
            read = config.optim.budget != "uniform" or step == len(plan) - 1
            losses.update(self._optimise(frame_index, step, records, read))
            self.step_count += 1
        self._update_pauses(frame_index, visible, losses)
        sync()
        timings["optimisation"] = (time.perf_counter() - start) * 1e3
        self.frames_seen += 1
        return StepReport(frame_index, timings, losses, created, grew, skipped, matches,
                          self._messages(matches, skipped))

    def finish(self) -> dict:
        """End of the stream: objects with fewer than optim.finish_min_steps steps train up to it
        (their keyframes as in the last frame, the background not), so an object created in the
        last frames is not meshed half-trained. Returns {instance id: steps added}. Deterministic
        (the draws follow the step counter), and a no-op once every object has the steps, so a
        resumed run finishes like an uninterrupted one."""
        target = self.config.optim.finish_min_steps
        added: dict[int, int] = {}
        if target <= 0 or self.frames_seen == 0:
            return added
        frame_index = self.frames_seen - 1
        step = self.config.optim.steps_per_frame  # past the frame's steps: the background is not stepped
        while True:
            young = sorted((record for record in self.records.values() if record.trained_steps < target),
                           key=lambda record: (record.size_class, record.slot))
            if not young:
                break
            self._optimise(frame_index, step, young, read_losses=False)
            self.step_count += 1
            step += 1
            for record in young:
                added[record.instance_id] = added.get(record.instance_id, 0) + 1
        sync()
        return added

    def _messages(self, matches: list, skipped: dict) -> list[str]:
        """Log lines of a frame: every prior attempt; each too-small instance once per run (process)."""
        lines = []
        for match in matches:
            outcome = f"initialised from {match.entry_name}" if match.success else match.reason
            lines.append(f"object {match.instance_id}: {outcome} ({match.seconds:.1f} s)")
        for instance_id, pixels in skipped.items():
            if instance_id not in self._skipped_reported:
                self._skipped_reported.add(instance_id)
                objects = self.config.objects
                later = (f"; created once its frames of >= {objects.min_sighting_pixels} pixels sum to "
                         f"{objects.min_accumulated_pixels}" if objects.min_accumulated_pixels > 0 else "")
                lines.append(f"instance {instance_id} skipped: {pixels} mask pixels < "
                             f"{objects.min_mask_pixels}{later} (logged once per instance)")
        return lines

    def _optimise(self, frame_index: int, step: int, records: list[ObjectRecord], read_losses: bool) -> dict:
        """One step of `records` (engine.budget's plan) and, in the first steps_per_frame steps of
        the frame, of the background; returns the step's losses by id if `read_losses`, else {}."""
        # Host->device traffic per step is the keyframe schedule only (passed to the sampler, one
        # transfer); the losses are read once, after every group's launches are queued, so the
        # host does not wait on the device inside the loop (engine.training).
        jobs = []
        by_class: dict[int, list] = {}
        for record in records:
            by_class.setdefault(record.size_class, []).append(record)
        for size_class in sorted(by_class):
            jobs.append((self.class_group(size_class), by_class[size_class]))
        if self.background_group is not None and self.background_record is not None and \
                step < self.config.optim.steps_per_frame:
            jobs.append((self.background_group, [self.background_record]))
        sampling = self.config.sampling
        intrinsics = tuple(float(v) for v in (self.intrinsics.fx, self.intrinsics.fy, self.intrinsics.cx,
                                              self.intrinsics.cy))
        pending = []
        for group, group_records in jobs:
            ids = [record.instance_id for record in group_records]
            keyframe_slots, keyframe_boxes = self.keyframes.schedule(ids, sampling.keyframes_per_step, frame_index,
                                                                     step)
            draw = RayDraw(self.store.arrays(), keyframe_slots, keyframe_boxes, intrinsics,
                           sampling.surface_band_m / 3.0, self.config.seed, self.step_count, sampling.near_limit_m,
                           sampling.other_object_margin_m if sampling.other_objects_free_space_only else -1.0)
            losses = group.step([record.slot for record in group_records], ids, self.kernel_loss, self.adamw, draw)
            for record in group_records:
                record.trained_steps += 1
            if read_losses:
                pending.append(losses)
        return {instance_id: terms for losses in pending for instance_id, terms in losses.by_id().items()}

    def _update_pauses(self, frame_index: int, visible: list, losses: dict) -> None:
        objects = self.config.objects
        for record in self.records.values():
            if record.instance_id in losses:
                record.loss_history = (record.loss_history + [losses[record.instance_id][3]])[-objects.pause_patience_frames:]
            if not objects.pause_converged:
                continue
            if record.instance_id in visible:
                record.paused = False
                continue
            history = record.loss_history
            unseen = frame_index - record.last_seen_frame
            if unseen >= objects.pause_patience_frames and len(history) >= objects.pause_patience_frames:
                # Converged: the loss no longer moves over the patience window.
                scale = max(abs(np.mean(history)), 1e-12)
                if max(history) - min(history) <= objects.pause_loss_range_frac * scale:
                    record.paused = True

    # ------------------------------------------------------------------ queries
    def object_ids(self) -> list[int]:
        return sorted(self.records)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> tuple[dict, dict]:
        """(arrays, JSON header) holding everything needed to continue the run bit for bit."""
        arrays = {"store": self.store.state_dict(), "clouds": self.clouds.state_dict(),
                  "background_clouds": self.background_clouds.state_dict()}
        self.class_group(0)  # "objects" is always there (the one class of the paper's layout)
        for size_class, group in self.object_groups.items():
            arrays[class_state_key(size_class)] = group.models.state_dict()
        if self.background_group is not None:
            arrays["background"] = self.background_group.models.state_dict()
        header = {
            "frames_seen": self.frames_seen,
            "step_count": self.step_count,
            "records": [record.to_json() for record in self.records.values()],
            "background_record": None if self.background_record is None else self.background_record.to_json(),
            "keyframes": self.keyframes.state(),
            "sightings": {str(i): sighting.to_json() for i, sighting in self.sightings.items()},
        }
        if self.priors is not None:
            header["priors"] = self.priors.state()
        return arrays, header

    def load_state_dict(self, arrays: dict, header: dict) -> None:
        for size_class in range(len(self.class_specs)):
            if class_state_key(size_class) in arrays:
                self.class_group(size_class).models.load_state_dict(arrays[class_state_key(size_class)])
        if self.background_group is not None:
            self.background_group.models.load_state_dict(arrays["background"])
        self.store.load_state_dict(arrays["store"])
        self.clouds.load_state_dict(arrays["clouds"])
        self.background_clouds.load_state_dict(arrays["background_clouds"])
        self.frames_seen = int(header["frames_seen"])
        self.step_count = int(header["step_count"])
        self.records = {}
        for data in header["records"]:
            record = ObjectRecord.from_json(data)
            self.records[record.instance_id] = record
        background = header["background_record"]
        self.background_record = None if background is None else ObjectRecord.from_json(background)
        self.keyframes.load_state(header["keyframes"])
        self.sightings = {int(i): Sighting(**data) for i, data in header.get("sightings", {}).items()}
        if self.priors is not None:
            self.priors.load_state(header.get("priors", {}))

    # ------------------------------------------------------------------ meshes and reports
    def meshes(self, warp_device: str = "cpu") -> dict:
        """instance id -> coloured world-frame mesh (None where a model holds no surface yet), cut to
        the region meshing.clip_region names."""
        meshing = self.config.meshing
        self._extractions = {}
        depth_images = instances = poses = None
        if meshing.carve_free_space or meshing.refine_to_depth or meshing.cut_at_support or meshing.mirror_symmetry:
            depth_images, instances, poses = self._stored_frames()
        for instance_id, record in sorted(self.records.items()):
            share = self._label_consistent_share(instance_id)
            if share is not None and share < self.config.objects.min_label_consistent_share:
                self._extractions[instance_id] = Extraction(None, float("nan"), float("nan"), outvoted_share=share)
                continue
            region = None if meshing.clip_region == "cube" else self._mesh_region(record)
            slots = [slot for slot, _ in self.keyframes.candidates(instance_id)]
            free_space = self._free_space_evidence(slots, depth_images, poses) if meshing.carve_free_space else None
            depth = (self._depth_evidence(instance_id, slots, depth_images, instances, poses)
                     if meshing.refine_to_depth else None)
            support = (self._support_plane(record, slots, depth_images, instances, poses)
                       if meshing.cut_at_support else None)
            mirror = (self._mirror_evidence(record, slots, depth_images, poses, warp_device, free_space)
                      if meshing.mirror_symmetry else None)
            self._extractions[instance_id] = extract(self.group_of(record), record.slot, meshing.voxel_size_m,
                                                     meshing.max_lattice_side, warp_device, region=region,
                                                     min_component_area_frac=meshing.min_component_area_frac,
                                                     close_cuts=meshing.close_cuts, free_space=free_space,
                                                     depth=depth, support_plane=support, mirror=mirror)
        return {instance_id: extraction.mesh for instance_id, extraction in self._extractions.items()}

    def _label_consistent_share(self, instance_id: int) -> float | None:
        """Share of the object's confirmed voxels (seen in cloud_min_frames frames) that the label
        vote keeps; None without the vote or without a confirmed voxel."""
        config = self.clouds.config
        if config.max_foreign_ratio <= 0:
            return None
        cloud = self.clouds.cloud(instance_id)
        confirmed = cloud.frames >= config.min_frames
        if not confirmed.any():
            return None
        kept = confirmed & label_consistent(cloud.frames, cloud.foreign_frames, config)
        return float(kept.sum() / confirmed.sum())

    def _stored_frames(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Depth [slots, H, W], instance ids [slots, H, W] and T_wc [slots, 4, 4] of every frame
        slot, read from the device once."""
        _, depth, instance, pose = self.store.arrays()
        return depth.to_numpy(), instance.to_numpy(), pose.to_numpy().astype(np.float64)

    # The evidence below comes from the frame slots of an object's real keyframes (its buffer and
    # the recent frames that show it; never views synthesised from a library prior).
    def _free_space_evidence(self, slots: list, depth: np.ndarray, pose: np.ndarray) -> FreeSpaceEvidence:
        meshing = self.config.meshing
        return FreeSpaceEvidence([(depth[slot], pose[slot]) for slot in slots], self.intrinsics,
                                 meshing.free_space_tolerance_m, meshing.free_space_window_px,
                                 meshing.free_space_min_views)

    def _depth_evidence(self, instance_id: int, slots: list, depth: np.ndarray, instance: np.ndarray,
                        pose: np.ndarray) -> DepthEvidence:
        meshing = self.config.meshing
        return DepthEvidence(_labelled_views(slots, depth, instance, pose), self.intrinsics, instance_id,
                             meshing.refine_max_shift_m, meshing.refine_min_cos)

    def _support_plane(self, record: ObjectRecord, slots: list, depth: np.ndarray, instance: np.ndarray,
                       pose: np.ndarray) -> tuple | None:
        """(up, height) of the surface `record`'s object rests on, from its keyframes; None when
        they show none."""
        meshing = self.config.meshing
        up = np.asarray(meshing.support_up, np.float64)
        up = up / np.linalg.norm(up)
        evidence = SupportEvidence(_labelled_views(slots, depth, instance, pose), self.intrinsics,
                                   record.instance_id, up, meshing.support_band_m, meshing.support_contact_m,
                                   meshing.support_min_points, meshing.support_min_peak_frac)
        # the object box's world-axis bounds (object = rotation @ world + translation)
        corners_world = (box_corners(record.lower, record.upper) - record.translation) @ record.rotation
        height = support_height(evidence, corners_world.min(axis=0), corners_world.max(axis=0))
        return None if height is None else (up, height)

    def _mirror_evidence(self, record: ObjectRecord, slots: list, depth: np.ndarray, pose: np.ndarray,
                         warp_device: str, free_space: FreeSpaceEvidence | None) -> MirrorEvidence | None:
        """The mirror planes of `record`'s object (engine.symmetry) from its cloud's observed voxels,
        checked against its keyframes' free space (`free_space`, the carving's; built here when
        carving is off); None when no plane passes."""
        meshing = self.config.meshing
        cloud = self.clouds.cloud(record.instance_id)
        points = self._observed_points(record.instance_id, cloud)
        views = [(depth[slot], pose[slot]) for slot in slots]
        if points is None or not views:
            return None
        search = SymmetrySearch(up=np.asarray(meshing.support_up, np.float64),
                                support_m=meshing.mirror_support_voxels * cloud.voxel_size,
                                min_support=meshing.mirror_min_support,
                                max_contradiction=meshing.mirror_max_contradiction,
                                max_planes=meshing.mirror_max_planes, angle_step_deg=meshing.mirror_angle_step_deg,
                                min_points=meshing.mirror_min_points)
        if free_space is None:
            free_space = self._free_space_evidence(slots, depth, pose)
        planes = find_mirror_planes(points, lambda p: free_space.free(p, warp_device), search)
        if not planes:
            return None
        return MirrorEvidence(planes, ObservedSpace(views, self.intrinsics, meshing.mirror_observed_tau_m))

    def _observed_points(self, instance_id: int, cloud=None) -> np.ndarray | None:
        """World points of the object's cloud voxels seen in objects.cloud_min_frames frames that the
        label vote keeps; None when there are none."""
        cloud = self.clouds.cloud(instance_id) if cloud is None else cloud
        seen = (cloud.frames >= self.config.objects.cloud_min_frames) \
            & label_consistent(cloud.frames, cloud.foreign_frames, self.clouds.config)
        return cloud.points[seen] if seen.any() else None

    def _mesh_region(self, record: ObjectRecord) -> np.ndarray:
        """The part of `record`'s unit cube its mesh may occupy (meshing.clip_region 'box' or
        'observed'), cube coordinates (lower xyz, upper xyz)."""
        lower, upper = record.lower, record.upper
        cloud = self.clouds.cloud(record.instance_id) if self.config.meshing.clip_region == "observed" else None
        if cloud is not None:
            observed = self._observed_points(record.instance_id, cloud)
            if observed is not None:
                points = observed @ record.rotation.T + record.translation
                margin = self.config.objects.box_margin_frac * (points.max(axis=0) - points.min(axis=0)) \
                    + 0.5 * cloud.voxel_size
                lower = np.minimum(lower, points.min(axis=0) - margin)
                upper = np.maximum(upper, points.max(axis=0) + margin)
        margin = self.config.meshing.clip_margin_m
        return box_in_cube(cube_transform(record.lower, record.upper), lower - margin, upper + margin)

    def background_mesh(self, warp_device: str = "cpu"):
        """The background model's world-frame mesh (None when disabled or without a surface yet)."""
        if self.background_group is None or self.background_record is None:
            return None
        meshing = self.config.meshing
        return extract_mesh(self.background_group, 0, meshing.background_voxel_size_m,
                            meshing.background_max_lattice_side, warp_device)

    def object_records(self) -> list[ObjectRecord]:
        """The objects' records (boxes, object frames, library entries), by instance id."""
        return [self.records[instance_id] for instance_id in sorted(self.records)]

    def object_report(self) -> dict:
        """objects.json: every object seen or in the ground truth, whether it got a mesh at the last
        `meshes()` call and why not (engine.object_report)."""
        rows = []
        for instance_id in sorted(set(self.sightings) | set(self.records) | set(self.object_names)):
            record = self.records.get(instance_id)
            extraction = self._extractions.get(instance_id)
            has_mesh = extraction is not None and extraction.mesh is not None
            row = object_status(self.sightings.get(instance_id), record, has_mesh,
                                "" if extraction is None else extraction.why_empty(), self.frames_seen, self.config,
                                outvoted=extraction is not None and extraction.outvoted_share is not None)
            if extraction is not None:
                row["faces"] = 0 if extraction.mesh is None else len(extraction.mesh.faces)
                row["components_dropped"] = extraction.components_dropped
                row["area_dropped_m2"] = extraction.area_dropped_m2
                row["nodes_carved"] = extraction.nodes_carved
                row["vertices_refined"] = extraction.vertices_refined
                row["mean_refinement_mm"] = round(1000.0 * extraction.mean_refinement_m, 3)
                row["support_height_m"] = (None if extraction.support_height_m is None
                                           else round(extraction.support_height_m, 4))
                row["mirror_planes"] = [plane.to_json() for plane in extraction.mirror_planes]
                row["nodes_mirrored"] = extraction.nodes_mirrored
            rows.append({"instance_id": instance_id, "name": self.object_names.get(instance_id), **row})
        return {"frames": self.frames_seen, "objects": rows,
                "without_mesh": [row["instance_id"] for row in rows if row["status"] != "mesh"]}

    def report(self) -> dict:
        """objects.json (which objects have a mesh, why the others do not) and, with a library,
        priors.json (per object, retrieval/registration attempts and the entry used)."""
        reports = {OBJECTS_REPORT: self.object_report()}
        if self.priors is not None:
            reports["priors.json"] = self.priors.report()
        return reports


def _labelled_views(slots: list, depth: np.ndarray, instance: np.ndarray, pose: np.ndarray) -> list:
    """(depth, instance ids, T_wc) of each frame slot in `slots`."""
    # the store keeps poses in float32: nearest_rigid restores what check_rigid accepts
    return [(depth[slot], instance[slot], nearest_rigid(pose[slot])) for slot in slots]


def create(config: MapperConfig, sequence, warp_device: str = "cpu") -> Mapper:
    """The mapper of method 'ours' for an `engine.datasets` sequence."""
    try:
        return Mapper(config, sequence.intrinsics, sequence.intrinsics.height, sequence.intrinsics.width,
                      warp_device=warp_device, class_names=sequence.class_names, ground_truth=sequence.objects,
                      background_classes=sequence.background_classes)
    except LibraryError as error:
        raise MethodError(f"object priors: {error}") from None


register_method("ours", create, capabilities=Mapper.capabilities,
                description="neural object models, all trained at once (the paper's method)")
