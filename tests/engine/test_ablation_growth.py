"""Grid-interpolation ablation: alignment on growth events, and the real effect on a scene built to
make one box grow once."""
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from engine.benchmarks.growth_ablation import run_growth_ablation
from engine.evaluation.ablation import GrowthAblationConfig, RunHistory, aligned_values, read_history, summarise
from engine.evaluation.metrics import EvaluationError
from kernels.common.atomic_io import write_json
from kernels.common.camera import Intrinsics, look_at
from test_evaluation_synthetic import SceneObject, render, write_sequence

pytestmark = pytest.mark.slow  # end to end: whole runs, library builds or CLI processes


def test_values_are_aligned_on_each_growth_and_summarised():
    history = RunHistory(frames=12, created={1: 0, 2: 0}, growths=[(3, 1), (7, 1), (5, 2)],
                         snapshots={})
    curves = {1: {n: float(10 * n) for n in range(1, 13)}, 2: {4: None, 6: 60.0, 8: 80.0}}
    config = GrowthAblationConfig(window_before=2, window_after=3)
    values = aligned_values(history, curves, config)
    assert sorted(values) == [-2, -1, 0, 1, 2, 3]
    # mesh n lies at offset n - 1 - g: object 1 at g = 3 -> n = 2..7, at g = 7 -> n = 6..11; object 2 (g = 5): n = 6, 8
    assert sorted(values[0]) == [40.0, 60.0, 80.0]
    assert sorted(values[-2]) == [20.0, 60.0]  # object 2's n = 4 has no value (None)
    assert sorted(values[2]) == [60.0, 80.0, 100.0]
    summary = summarise(values)
    assert summary["0"]["n"] == 3 and summary["0"]["mean"] == pytest.approx(60.0)
    assert summary["0"]["median"] == 60.0 and summary["0"]["p20"] == pytest.approx(np.percentile([40, 60, 80], 20))
    empty = summarise({5: []})["5"]
    assert empty["n"] == 0 and empty["mean"] is None


def test_history_reads_events_and_expects_every_snapshot(tmp_path):
    run = tmp_path / "run"
    (run / "meshes_frame_4").mkdir(parents=True)
    (run / "meshes").mkdir()
    trimesh.creation.box().export(run / "meshes_frame_4" / "obj_3.ply")
    trimesh.creation.box().export(run / "meshes" / "obj_3.ply")
    write_json(run / "config.json", {"dataset": {"path": "x", "frames": 7}, "mapper": {"meshing": {"every_n_frames": 2}}})
    rows = [{"frame": 0, "created": [], "grew": []}, {"frame": 1, "created": [0, 3], "grew": []},
            {"frame": 2, "created": [], "grew": [0, 3]}, {"frame": 5, "created": [], "grew": [3]}]
    (run / "losses.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    history = read_history(run)
    assert history.frames == 7 and history.created == {3: 1}
    assert history.growths == [(2, 3), (5, 3)]  # the background (id 0) is left out
    # n = 2 and 6 were due but not written (no surface yet): present, with no mesh
    assert sorted(history.snapshots) == [2, 4, 6, 7]
    assert history.snapshots[2] == {} and set(history.snapshots[4]) == {3} and set(history.snapshots[7]) == {3}
    (run / "losses.jsonl").write_text("not json\n")
    with pytest.raises(EvaluationError, match=r"losses.jsonl:1"):
        read_history(run)


CAMERA = Intrinsics(fx=240.0, fy=240.0, cx=79.5, cy=59.5, width=160, height=120)
VIEW_CHANGE = 10  # frames 0..9 see ~60 % of the bar, frames 10.. the whole bar
FRAMES = 16
TINY = {"sampling": {"rays_per_object": 384, "keyframes_per_step": 2}, "keyframes": {"object_interval": 4},
        "optim": {"steps_per_frame": 10, "grid_lr": 0.02, "mlp_lr": 0.002, "finish_min_steps": 0},
        "background": {"enabled": False},
        "meshing": {"voxel_size_m": 0.008}, "checkpoint": {"every_n_frames": 0}}


def bar_sequence(root: Path) -> Path:
    table = trimesh.creation.box(extents=(1.2, 1.2, 0.02))
    table.apply_translation((0.0, 0.0, -0.01))
    bar = trimesh.creation.box(extents=(0.36, 0.08, 0.08))
    bar.apply_translation((0.0, 0.0, 0.04))
    objects = [SceneObject(0, table, (0.6, 0.5, 0.4), "table", "table"),
               SceneObject(1, bar, (0.9, 0.2, 0.2), "bar_0", "box")]
    partial, whole = look_at((-0.12, -0.35, 0.30), (-0.12, 0.0, 0.04)), look_at((0.0, -0.45, 0.35), (0.0, 0.0, 0.04))
    frames = [render(objects, CAMERA, partial if i < VIEW_CHANGE else whole, index=i) for i in range(FRAMES)]
    return write_sequence(root, frames, objects)


@pytest.fixture(scope="module")
def ablation(tmp_path_factory):
    from engine.config import load_config

    root = tmp_path_factory.mktemp("growth")
    sequence = bar_sequence(root / "scene")
    config = GrowthAblationConfig(mesh_every=1, window_before=3, window_after=4)
    result = run_growth_ablation(sequence, root / "out", load_config(TINY), config=config, log=lambda m: None)
    return root / "out", result


def test_outputs_are_written(ablation):
    out, result = ablation
    saved = json.loads((out / "ablation.json").read_text())
    assert saved["offsets"] == list(range(-3, 5)) and set(saved["variants"]) == {"interpolate", "reinitialise"}
    assert (out / "ablation.png").read_bytes()[:4] == b"\x89PNG"
    assert "| 0 |" in (out / "ablation.md").read_text()
    for name in ("interpolate", "reinitialise"):
        assert json.loads((out / name / "config.json").read_text())["mapper"]["objects"]["reinitialise_on_growth"] \
            == (name == "reinitialise")


def test_reinitialising_loses_the_fitted_surface_where_interpolation_keeps_it(ablation):
    _, result = ablation
    interpolate, reinitialise = result["variants"]["interpolate"], result["variants"]["reinitialise"]
    # one growth, of the bar, one frame after the view change: a voxel must be seen in two frames
    # before it may extend a box
    assert interpolate["growth_events"] == reinitialise["growth_events"] == [[VIEW_CHANGE + 1, 1]]
    curve_i, curve_r = interpolate["curves"]["1"], reinitialise["curves"]["1"]
    for n in range(VIEW_CHANGE - 2, VIEW_CHANGE + 2):  # the runs are the same until the growth
        assert curve_i[str(n)] == pytest.approx(curve_r[str(n)], abs=1.0), n
    before = interpolate["window"]["-2"]["mean"]  # fitted on the first view, before the new one
    after_i, after_r = interpolate["window"]["0"]["mean"], reinitialise["window"]["0"]["mean"]
    assert before > 90.0, "the bar must be fitted before the growth for the comparison to mean anything"
    assert after_i > before - 10.0  # interpolation keeps the surface (and the grown box admits the rest)
    assert after_r < after_i - 20.0  # re-initialised grids start over
    # ... and re-initialisation recovers with more frames
    assert reinitialise["window"]["4"]["mean"] > after_r + 10.0
