"""objects.json (engine.object_report): every object without a mesh is listed with the right reason."""
import types

import pytest

from engine.config import load_config
from engine.object_report import Sighting, object_status, record_sightings, summary_lines

CONFIG = load_config()  # min_mask_pixels 100, min_sighting_pixels 20, min_accumulated_pixels 500, report_min_training_steps 40


def sighting(pixels_per_frame):
    sightings = {}
    for frame, pixels in enumerate(pixels_per_frame):
        record_sightings(sightings, frame, {7: pixels}, CONFIG.objects)
    return sightings[7]


def record(created_frame, trained_steps):
    return types.SimpleNamespace(created_frame=created_frame, trained_steps=trained_steps)


def test_sightings_count_frames_in_view_and_over_the_threshold():
    seen = sighting([30, 120, 99, 100, 19])
    assert (seen.first_frame, seen.last_frame, seen.frames_in_view, seen.frames_over_threshold,
            seen.max_mask_pixels, seen.sighting_pixels) == (0, 4, 5, 2, 120, 349)


@pytest.mark.parametrize("seen, model, has_mesh, status, words", [
    (None, None, False, "never_in_view", "no frame"),
    (sighting([40, 60]), None, False, "below_pixel_threshold", "at most 60"),
    (sighting([40, 60, 10]), None, False, "below_pixel_threshold", "20 pixels or more sum to 100 (< 500)"),
    (sighting([40, 160]), None, False, "box_not_confirmed", "in 1 frames"),
    (sighting([160] * 80), record(69, 22), False, "too_few_steps", "frame 69 of 80"),
    (sighting([160] * 80), record(3, 154), False, "no_surface", "after 154 optimisation steps"),
    (sighting([160] * 80), record(3, 154), True, "mesh", ""),
])
def test_each_object_without_a_mesh_gets_its_reason(seen, model, has_mesh, status, words):
    row = object_status(seen, model, has_mesh, "no surface: occupancy below 0.5 everywhere in its box (max 0.31)",
                        80, CONFIG)
    assert row["status"] == status and words in row["reason"]
    assert (row["created_frame"] is None) == (model is None)


def test_a_spurious_mask_is_reported_as_outvoted():
    from engine.meshing import Extraction

    why = Extraction(None, float("nan"), float("nan"), outvoted_share=0.02).why_empty()
    row = object_status(sighting([160] * 2), record(1, 154), False, why, 80, CONFIG, outvoted=True)
    assert row["status"] == "outvoted" and row["reason"].startswith("spurious mask: 2 % of its confirmed voxels")


def test_summary_lists_only_objects_without_a_mesh():
    report = {"objects": [
        {"instance_id": 1, "name": "table_1", "status": "mesh", "reason": ""},
        {"instance_id": 3, "name": "chair_2", "status": "never_in_view", "reason": "no frame's instance mask shows it"},
    ]}
    assert summary_lines(report) == ["no mesh for object 3 (chair_2): never_in_view: no frame's instance mask shows it"]
    assert Sighting(0, 0).to_json()["frames_in_view"] == 0
