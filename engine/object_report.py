"""Which objects ended with a mesh, and why the others did not (the run folder's objects.json).

An object can end without a mesh for one of these reasons (`status` in objects.json):

  never_in_view          a ground-truth object no frame's instance mask shows
  below_pixel_threshold  its mask never reached `objects.min_mask_pixels` in a frame, nor did its
                         frames of `objects.min_sighting_pixels` or more sum to
                         `objects.min_accumulated_pixels`
  box_not_confirmed      its mask reached the threshold, but its voxels never got a box (a voxel
                         counts once seen in `objects.cloud_min_frames` frames): no model was made
  outvoted               a model was made, but the frames that see its confirmed voxels label
                         them otherwise (its share kept by the label vote is under
                         `objects.min_label_consistent_share`): a spurious mask, not meshed
  too_few_steps          a model was made, too late to train: fewer than
                         `meshing.report_min_training_steps` optimisation steps by the end
  no_surface             a model trained long enough, whose occupancy never crosses the level in
                         its box (the small-component rule never drops an object's largest piece)

Objects with a mesh have status `mesh`.
"""
from __future__ import annotations

import dataclasses

OBJECTS_REPORT = "objects.json"
"""File name of the report in the run folder."""


@dataclasses.dataclass
class Sighting:
    """What the instance masks showed of one instance id over the run."""

    first_frame: int
    last_frame: int
    frames_in_view: int = 0
    """Frames whose mask holds any pixel of it."""
    frames_over_threshold: int = 0
    """Frames whose mask holds at least `objects.min_mask_pixels` of its pixels."""
    max_mask_pixels: int = 0
    sighting_pixels: int = 0
    """Mask pixels summed over the frames that hold at least `objects.min_sighting_pixels`."""

    def add(self, frame_index: int, pixels: int, min_mask_pixels: int, min_sighting_pixels: int) -> None:
        self.last_frame = frame_index
        self.frames_in_view += 1
        self.frames_over_threshold += int(pixels >= min_mask_pixels)
        self.max_mask_pixels = max(self.max_mask_pixels, int(pixels))
        self.sighting_pixels += int(pixels) if pixels >= min_sighting_pixels else 0

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def record_sightings(sightings: dict[int, Sighting], frame_index: int, pixel_counts: dict, objects) -> None:
    """Add one frame's mask pixel counts (instance id -> pixels) to `sightings` (in place); objects:
    the run's ObjectConfig."""
    for instance_id, pixels in pixel_counts.items():
        sighting = sightings.setdefault(int(instance_id), Sighting(frame_index, frame_index))
        sighting.add(frame_index, int(pixels), objects.min_mask_pixels, objects.min_sighting_pixels)


def object_status(sighting: Sighting | None, record, has_mesh: bool, why_empty: str, frames: int, config,
                  outvoted: bool = False) -> dict:
    """objects.json row of one object (without its id and name): status, reason in words, facts.

    record: its engine.objects.ObjectRecord, None when no model was made; why_empty: the mesh
    extraction's reason for an empty mesh (engine.meshing.Extraction.why_empty); config: MapperConfig;
    outvoted: the extraction dropped the object as a spurious mask."""
    row = {"sighting": None if sighting is None else sighting.to_json(),
           "created_frame": None if record is None else record.created_frame,
           "trained_steps": None if record is None else record.trained_steps}
    threshold = config.objects.min_mask_pixels
    if has_mesh:
        status, reason = "mesh", ""
    elif record is None and sighting is None:
        status, reason = "never_in_view", "no frame's instance mask shows it"
    elif record is None and sighting.frames_over_threshold == 0:
        objects = config.objects
        summed = (f"; its frames of {objects.min_sighting_pixels} pixels or more sum to {sighting.sighting_pixels} "
                  f"(< {objects.min_accumulated_pixels})" if objects.min_accumulated_pixels > 0 else "")
        status, reason = "below_pixel_threshold", (f"its mask never reached {threshold} pixels "
                                                   f"(at most {sighting.max_mask_pixels}, in view in "
                                                   f"{sighting.frames_in_view} frames){summed}")
    elif record is None:
        status, reason = "box_not_confirmed", (f"its mask reached {threshold} pixels in "
                                               f"{sighting.frames_over_threshold} frames, but its voxels never "
                                               f"got a box (each needs {config.objects.cloud_min_frames} frames)")
    elif outvoted:
        status, reason = "outvoted", why_empty
    elif record.trained_steps < config.meshing.report_min_training_steps:
        status, reason = "too_few_steps", (f"created too late: at frame {record.created_frame} of {frames}, "
                                           f"{record.trained_steps} optimisation steps "
                                           f"(< {config.meshing.report_min_training_steps})")
    else:
        status, reason = "no_surface", f"{why_empty} after {record.trained_steps} optimisation steps"
    return {"status": status, "reason": reason, **row}


def summary_lines(report: dict) -> list[str]:
    """One line per object of an objects.json report that has no mesh, saying why."""
    lines = []
    for row in report.get("objects", []):
        if row["status"] != "mesh":
            name = f" ({row['name']})" if row.get("name") else ""
            lines.append(f"no mesh for object {row['instance_id']}{name}: {row['status']}: {row['reason']}")
    return lines
