"""Error-coloured evaluation meshes (engine.evaluation.error_meshes) and `tools/evaluate.py --record`."""
import json

import numpy as np
import trimesh

from engine.cli.evaluate import main as evaluate_main
from engine.evaluation.error_meshes import error_colours, object_errors
from test_evaluation_run import make_run, scene  # noqa: F401  (the module-scoped synthetic scene fixture)
from test_viewer import column, read_recording

SHIFT_M = 0.006  # 0.3 of the 2 cm scale: no colour-bin boundary near it


def box_surface_distance(points, center, half):
    """Exact distance of points to the surface of an axis-aligned box (reference for the test)."""
    offset = np.abs(points - center) - half  # per axis: > 0 outside that slab
    outside = np.linalg.norm(np.maximum(offset, 0.0), axis=1)
    return np.where(offset.max(axis=1) > 0, outside, -offset.max(axis=1))  # inside: to the nearest face


def shifted_box(objects):
    box = objects[1].mesh.copy()
    for _ in range(2):
        box = box.subdivide()  # vertices inside the faces too, not only corners
    box.apply_translation((0.0, 0.0, SHIFT_M))
    return box


def test_reconstruction_vertices_are_coloured_by_their_distance_to_the_gt(scene, tmp_path):  # noqa: F811
    root, sequence_dir, objects = scene
    rec = shifted_box(objects)
    run = make_run(tmp_path / "run", sequence_dir, {1: rec})
    errors = {item.instance_id: item for item in object_errors(run, sequence_dir)}
    assert set(errors) == {1, 2}
    gt_box = objects[1].mesh
    center, half = gt_box.bounds.mean(axis=0), gt_box.extents / 2
    expected = box_surface_distance(np.asarray(rec.vertices), center, half)
    assert {round(d, 6) for d in expected} >= {0.0, SHIFT_M}  # both kinds of vertex are there
    box = errors[1]
    assert np.allclose(box.accuracy_m, expected, atol=1e-6)
    colours = np.asarray(box.reconstruction.visual.vertex_colors)
    assert np.array_equal(colours[expected < 1e-9], np.repeat(error_colours([0.0], 0.02), (expected < 1e-9).sum(), 0))
    at_shift = np.isclose(expected, SHIFT_M)
    assert np.array_equal(colours[at_shift], np.repeat(error_colours([SHIFT_M], 0.02), at_shift.sum(), 0))
    assert not np.array_equal(error_colours([0.0], 0.02), error_colours([SHIFT_M], 0.02))
    # the GT box, subdivided to 1 cm edges, is coloured by its distance to the reconstruction; the
    # missing ball is all top colour
    assert len(box.gt.vertices) > 10 * len(gt_box.vertices) and box.gt.edges_unique_length.max() <= 0.01 + 1e-9
    assert np.isclose(box.gt.area, gt_box.area)
    gt_expected = box_surface_distance(np.asarray(box.gt.vertices), center + (0, 0, SHIFT_M), half)
    assert np.allclose(box.completion_m, gt_expected, atol=1e-6)
    assert np.array_equal(box.gt.visual.vertex_colors, error_colours(box.completion_m, 0.02))
    ball = errors[2]
    assert ball.reconstruction is None and np.all(np.isinf(ball.completion_m))
    assert np.all(np.asarray(ball.gt.visual.vertex_colors) == error_colours([1.0], 0.02))


def test_cli_writes_error_meshes_legend_and_recording(scene, tmp_path):  # noqa: F811
    root, sequence_dir, objects = scene
    run = make_run(tmp_path / "run", sequence_dir, {1: shifted_box(objects)})
    recording = tmp_path / "eval.rrd"
    assert evaluate_main([str(run), "--gt", str(sequence_dir), "--density", "3", "--scene-density", "0.3",
                          "--frame-stride", "4", "--no-scene", "--record", str(recording)]) == 0
    eval_dir = run / "eval"
    assert (eval_dir / "error_obj_1.ply").is_file() and not (eval_dir / "error_obj_2.ply").exists()
    saved = trimesh.load(eval_dir / "error_obj_1.ply", process=False)
    summary = json.loads((eval_dir / "metrics.json").read_text())["error_meshes"]
    assert summary["colormap"] == "turbo" and summary["scale_cm"] == 2.0
    assert summary["objects"]["1"]["vertices"] == len(saved.vertices)
    assert 0.0 <= summary["objects"]["1"]["median_cm"] <= 100 * SHIFT_M + 1e-4
    markdown = (eval_dir / "metrics.md").read_text()
    assert "**Error meshes**" in markdown and "turbo" in markdown
    for stop in summary["stops"]:
        assert stop["hex"] in markdown
    assert summary["stops"][0]["hex"] == "#%02x%02x%02x" % tuple(error_colours([0.0], 0.02)[0, :3])

    entities, _, batches = read_recording(recording)
    assert {"/gt/obj_1", "/gt/obj_2", "/reconstruction/obj_1", "/legend"} <= entities
    assert "/reconstruction/obj_2" not in entities
    recorded = np.array(column(batches["/reconstruction/obj_1"], "Mesh3D:vertex_colors")[0], np.uint32)
    packed = np.asarray(saved.visual.vertex_colors, np.uint32) @ np.array([1 << 24, 1 << 16, 1 << 8, 1], np.uint32)
    assert np.array_equal(recorded, packed)  # rerun stores 0xRRGGBBAA
