"""evaluate_run / tools/evaluate.py on a run folder with known answers, and its refusals."""
import json
import shutil

import numpy as np
import pytest
import trimesh

from engine.cli.evaluate import main as evaluate_main
from engine.evaluation.config import EvaluationConfig
from engine.evaluation.metrics import EvaluationError
from engine.evaluation.run import evaluate_run
from kernels.common.atomic_io import write_json
from test_evaluation_synthetic import orbit_poses, render_sequence, tabletop_objects, write_sequence

FAST = EvaluationConfig(object_density_per_m2=3e4, scene_density_per_m2=3e3)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """(scene dir, sequence dir, objects) of the synthetic table top, 8 frames."""
    root = tmp_path_factory.mktemp("tabletop")
    objects = tabletop_objects()
    sequence_dir = write_sequence(root, render_sequence(objects, orbit_poses(8)), objects)
    return root, sequence_dir, objects


def make_run(run_dir, sequence_dir, object_meshes: dict, scene_mesh=None):
    (run_dir / "meshes").mkdir(parents=True, exist_ok=True)
    for instance_id, mesh in object_meshes.items():
        mesh.export(run_dir / "meshes" / f"obj_{instance_id}.ply")
    if scene_mesh is not None:
        scene_mesh.export(run_dir / "scene.ply")
    write_json(run_dir / "config.json", {"dataset": {"path": str(sequence_dir)}, "method": "test", "seed": 0})
    return run_dir


def test_perfect_box_and_missing_ball(scene, tmp_path):
    root, sequence_dir, objects = scene
    table, box, ball = objects
    run = make_run(tmp_path / "run", sequence_dir, {1: box.mesh},
                   scene_mesh=trimesh.util.concatenate([table.mesh, box.mesh]))
    metrics = evaluate_run(run, root, FAST)  # a scene folder: the sequence is picked by name
    assert metrics["gt_sequence"] == str(sequence_dir.resolve())
    box_result, ball_result = metrics["objects"]["1"], metrics["objects"]["2"]
    assert box_result["surface"]["whole"]["acc_cm"] < 1e-4 and box_result["surface"]["whole"]["comp_cm"] < 1e-4
    assert box_result["surface"]["seen"]["cr_5mm_pct"] == 100.0
    # the box stands on the table: its bottom is never seen, and is culled from the GT and the
    # reconstruction alike, so the exact box is exact on seen parts too
    assert box_result["surface"]["seen"]["acc_cm"] < 1e-4 and box_result["vertex"]["seen"]["acc_cm"] < 1e-4
    assert 60.0 < box_result["seen_gt_area_pct"] < 95.0
    assert box_result["seen_rec_area_pct"] == pytest.approx(box_result["seen_gt_area_pct"], abs=2.0)
    assert ball_result["reconstructed"] is False and ball_result["surface"]["whole"]["cr_1cm_pct"] == 0.0
    mean = metrics["object_mean"]["surface"]["whole"]
    assert mean["cr_1cm_pct"] == pytest.approx(50.0) and mean["missing_ids"] == [2]
    assert mean["n_objects"] == 2 and mean["n_reconstructed"] == 1
    assert metrics["object_mean"]["vertex"]["whole"]["cr_1cm_pct"] == pytest.approx(50.0)
    # scene level: table + box reconstructed exactly, the ball missing
    scene_whole = metrics["scene"]["surface"]["whole"]
    ball_share = ball.mesh.area / sum(o.mesh.area for o in objects)
    assert scene_whole["acc_cm"] < 1e-4
    assert scene_whole["cr_5mm_pct"] == pytest.approx(100.0 * (1.0 - ball_share), abs=1.5)


def test_cli_writes_json_markdown_and_figure(scene, tmp_path, capsys):
    root, sequence_dir, objects = scene
    run = make_run(tmp_path / "run", sequence_dir, {1: objects[1].mesh, 2: objects[2].mesh})
    code = evaluate_main([str(run), "--gt", str(sequence_dir), "--density", "3", "--scene-density", "0.3",
                          "--frame-stride", "2"])
    assert code == 0
    saved = json.loads((run / "eval" / "metrics.json").read_text())
    mean = saved["object_mean"]["surface"]["seen"]
    assert {"acc_cm", "comp_cm", "cr_5mm_pct", "cr_1cm_pct", "cr_5cm_pct", "n_objects"} <= set(mean)
    assert saved["config"]["frames_used_for_culling"] == 4
    assert saved["scene"]["scene_mesh_written"] is False  # scene level falls back to the object meshes
    assert (run / "eval" / "per_object.png").read_bytes()[:4] == b"\x89PNG"
    markdown = (run / "eval" / "metrics.md").read_text()
    assert "| mean (surface) |" in markdown and "ball_0" in markdown
    ball_row = next(line for line in markdown.splitlines() if line.startswith("| 2 ball_0 |"))
    assert ball_row.endswith(f"| {saved['objects']['2']['seen_gt_area_pct']:.1f} |")  # the seen GT area column
    assert "| mean (vertex) |" in capsys.readouterr().out


def test_reconstructed_id_unknown_to_the_gt_is_refused(scene, tmp_path):
    root, sequence_dir, objects = scene
    run = make_run(tmp_path / "run", sequence_dir, {1: objects[1].mesh, 9: objects[2].mesh})
    with pytest.raises(EvaluationError, match=r"obj_9\.ply.*GT ids: \[1, 2\]"):
        evaluate_run(run, sequence_dir, FAST)


def test_missing_gt_mesh_is_named(scene, tmp_path):
    root, sequence_dir, objects = scene
    copy = tmp_path / "gt"
    shutil.copytree(root, copy)
    (copy / "meshes" / "obj_2.ply").unlink()
    run = make_run(tmp_path / "run", copy / sequence_dir.name, {1: objects[1].mesh})
    with pytest.raises(EvaluationError, match=r"object 2 \(ball_0\).*obj_2\.ply"):
        evaluate_run(run, copy, FAST)


def test_wrong_sequence_or_run_folder_is_explained(scene, tmp_path, capsys):
    root, sequence_dir, objects = scene
    run = make_run(tmp_path / "run", root / "seq7", {1: objects[1].mesh})
    with pytest.raises(EvaluationError, match=r"no sequence 'seq7'.*\['seq0'\]"):
        evaluate_run(run, root, FAST)
    with pytest.raises(EvaluationError, match="config.json not found"):
        evaluate_run(tmp_path / "nothing", root, FAST)
    assert evaluate_main([str(tmp_path / "nothing"), "--gt", str(root)]) == 2
    assert "config.json not found" in capsys.readouterr().err


def test_results_are_deterministic_for_a_seed(scene, tmp_path):
    root, sequence_dir, objects = scene
    shifted = objects[2].mesh.copy()
    shifted.apply_translation((0.003, 0.0, 0.0))
    run = make_run(tmp_path / "run", sequence_dir, {2: shifted})
    config = EvaluationConfig(object_density_per_m2=3e4, evaluate_scene=False)
    first, second = evaluate_run(run, sequence_dir, config), evaluate_run(run, sequence_dir, config)
    assert first["objects"] == second["objects"] and first["scene"] is None
    accuracy = first["objects"]["2"]["surface"]["whole"]["acc_cm"]
    # a sphere shifted by d: the surface gap is d |cos(angle to the shift)|, mean d / 2 = 0.15 cm
    assert accuracy == pytest.approx(0.15, abs=0.01)
    other = evaluate_run(run, sequence_dir, EvaluationConfig(object_density_per_m2=3e4, evaluate_scene=False, seed=1))
    assert other["objects"]["2"]["surface"]["whole"]["acc_cm"] != accuracy
    assert np.isclose(other["objects"]["2"]["surface"]["whole"]["acc_cm"], accuracy, rtol=0.05)
