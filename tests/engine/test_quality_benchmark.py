"""`tools/benchmark.py quality` end to end on a tiny smoke scene: both methods, one table, saved."""
import json

import pytest

from engine.benchmarks import quality, scene_data

pytestmark = pytest.mark.slow  # end to end: whole runs, library builds or CLI processes

TINY = {"sampling": {"rays_per_object": 256, "keyframes_per_step": 2}, "optim": {"steps_per_frame": 2, "finish_min_steps": 0},
        "background": {"rays": 256}, "meshing": {"voxel_size_m": 0.02}, "checkpoint": {"every_n_frames": 0}}
FRAMES, WIDTH, HEIGHT = 6, 160, 120


@pytest.fixture(scope="module")
def quality_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("quality")
    config = root / "tiny.json"
    config.write_text(json.dumps(TINY))
    argv = ["--scenes", "smoke", "--frames", str(FRAMES), "--width", str(WIDTH), "--height", str(HEIGHT),
            "--data", str(root / "data"), "--out", str(root / "out"), "--config", str(config), "--density", "1"]
    return root, quality.main(argv)


def test_table_has_both_methods_side_by_side(quality_run, capsys):
    root, code = quality_run
    assert code == 0
    saved = json.loads((root / "out" / "quality.json").read_text())
    rows = saved["scenes"]["smoke"]
    assert set(rows) == {"ours", "tsdf"}
    for method, row in rows.items():
        for part in ("seen", "whole"):
            assert {f"{part}_acc_cm", f"{part}_comp_cm", f"{part}_cr_5mm_pct", f"{part}_cr_1cm_pct",
                    f"{part}_cr_5cm_pct"} <= set(row)
        assert row["ms_per_frame"] > 0 and row["n_objects"] == 3
        assert (root / "out" / "smoke" / method / "eval" / "metrics.json").is_file()
    # the TSDF baseline fuses exact depth: on seen parts it is close (a handful of 5 mm voxels)
    tsdf = rows["tsdf"]
    assert tsdf["n_reconstructed"] == 3 and tsdf["seen_acc_cm"] < 1.0 and tsdf["seen_cr_5cm_pct"] > 90.0
    # the table repeats the JSON's numbers
    table = (root / "out" / "quality.md").read_text()
    tsdf_line = next(line for line in table.splitlines() if line.startswith("| smoke | tsdf |"))
    assert f"{tsdf['seen_acc_cm']:.2f}" in tsdf_line and f"{tsdf['whole_cr_1cm_pct']:.1f}" in tsdf_line
    assert any(line.startswith("| smoke | ours |") for line in table.splitlines())
    assert "whole CR 5cm %" in table.splitlines()[0]


def test_an_existing_scene_is_reused_not_regenerated(quality_run, monkeypatch):
    root, _ = quality_run

    def refuse(*args, **kwargs):
        raise AssertionError("the scene was generated again")

    monkeypatch.setattr(scene_data, "generate_scene", refuse)
    messages = []
    sequence = scene_data.ensure_scene("smoke", root / "data", frames=FRAMES, width=WIDTH, height=HEIGHT, seed=0,
                                       log=messages.append)
    assert (sequence / "scene.json").is_file() and messages[0].startswith("reusing")


def test_bad_arguments_are_refused(tmp_path, capsys):
    assert quality.main(["--methods", "ours,vmap", "--out", str(tmp_path)]) == 2
    assert "--methods" in capsys.readouterr().err
