"""Issue 14, silent wrong results (cases 4-8): each now gives the right answer or a one-line error."""
from __future__ import annotations

import json

import imageio.v3 as iio
import numpy as np
import pytest

from engine.output_folder import read_marker, write_marker
from tests.reliability.helpers import cli, copy_scene, edit_scene_json, reconstruct_cli, tsdf_run


def evaluate_cli(argv, capsys):
    from engine.cli.evaluate import main

    return cli(main, argv, capsys)


def test_case04_a_run_records_its_provenance_and_refuses_foreign_ground_truth(smoke_scene, tmp_path, capsys):
    run = tsdf_run(smoke_scene / "seq0", tmp_path / "run", capsys)
    dataset = json.loads((run / "config.json").read_text())["dataset"]
    assert dataset["path"] == str((smoke_scene / "seq0").resolve()) and dataset["generator_seed"] == 0
    assert len(dataset["scene_json_sha256"]) == 64
    other = copy_scene(smoke_scene, tmp_path, "other")  # another scene with a sequence of the same name

    def move_objects(data):
        data["generator"]["seed"] = 7
        for obj in data["objects"]:
            obj["T_world_object"][0][3] += 0.4

    edit_scene_json(other / "seq0", move_objects)
    code, _, err = evaluate_cli([run, "--gt", other, "--no-scene"], capsys)
    assert code == 2 and "not the ground truth of this run" in err and "--force-gt" in err, err
    assert not (run / "eval").exists()
    code, _, err = evaluate_cli([run, "--gt", other, "--no-scene", "--force-gt"], capsys)
    assert code == 0, err
    assert (run / "eval" / "metrics.json").exists()


def test_case04_regenerating_a_scene_removes_the_stale_sequences(tmp_path):
    from scenes.generator import generate_scene

    out = tmp_path / "scene"
    generate_scene("smoke", out, frames=2, seed=0, width=64, height=48, sequences=2, rearranged=True, progress=False)
    assert {"seq0", "seq1", "seq2_rearranged", "meshes_rearranged"} <= {p.name for p in out.iterdir()}
    (out / "notes.txt").write_text("mine")
    generate_scene("smoke", out, frames=2, seed=1, width=64, height=48, sequences=1, progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["meshes", "notes.txt", "seq0"]
    assert json.loads((out / "seq0" / "scene.json").read_text())["generator"]["seed"] == 1


def _background_with_instance_ids(scene_dir, first_id: int) -> set[int]:
    """Give the floor and the walls of every frame instance ids first_id, first_id + 1 (vMAP's
    Replica labels do); their class stays a background class. Returns the background classes."""
    sequence = scene_dir / "seq0"
    manifest = json.loads((sequence / "scene.json").read_text())
    background = set(manifest["background_classes"])
    for path in sorted((sequence / "semantic_instance").glob("*.png")):
        index = path.stem.split("_")[-1]
        instance = iio.imread(path)
        classes = iio.imread(sequence / "semantic_class" / f"semantic_class_{index}.png")
        for offset, class_id in enumerate(sorted(background - {0})):
            instance[(instance == 0) & (classes == class_id)] = first_id + offset
        iio.imwrite(path, instance)
    return background


@pytest.mark.xdist_group("paper-spec-f32")  # the mapper's object kernels: see tests/conftest.py
def test_case05_the_mapper_honours_background_classes(smoke_scene, tmp_path):
    from engine.backend import select
    from engine.config import load_config
    from engine.datasets import open_sequence
    from engine.mapper import create
    from engine.preprocess import background_by_class
    from tests.engine.test_mapper import SMALL

    scene = copy_scene(smoke_scene, tmp_path)
    _background_with_instance_ids(scene, 9)
    sequence = open_sequence(scene / "seq0")
    frame = sequence[0]
    assert (frame.instance >= 9).sum() > 1000
    relabelled = background_by_class(frame.instance, frame.semantic, sequence.background_classes)
    assert not (relabelled >= 9).any() and np.array_equal(relabelled[frame.instance < 9], frame.instance[frame.instance < 9])
    config = load_config(SMALL)  # the mapper tests' settings: their compiled kernels are reused
    mapper = create(config, sequence, select(config.backend).warp_device)
    for position in range(2):
        mapper.step(sequence[position])
    ids = {record.instance_id for record in mapper.object_records()}
    assert ids and ids <= {1, 2, 3}, ids


def test_case06_evaluating_an_unfinished_run_is_refused(smoke_scene, tmp_path, capsys):
    run = tsdf_run(smoke_scene / "seq0", tmp_path / "run", capsys)
    write_marker(run, "running", 1, 2, "tsdf")  # what a run killed after its first frame leaves
    code, _, err = evaluate_cli([run, "--gt", smoke_scene, "--no-scene"], capsys)
    assert code == 2 and "unfinished (1 of 2 frames" in err and "--allow-unfinished" in err, err
    assert not (run / "eval").exists()
    code, _, err = evaluate_cli([run, "--gt", smoke_scene, "--no-scene", "--allow-unfinished"], capsys)
    assert code == 0, err
    assert read_marker(run)["status"] == "running"


@pytest.mark.parametrize("damage, message", [
    ("cx", r"intrinsics cx = 1e\+06 pixels lies outside the 320x240 image"),
    ("depth_scale", "median depth .* is implausible .* depth_scale 1 "),
    ("zero_depth", "depth is 0 \\(invalid\\) at every pixel"),
])
def test_case07_implausible_inputs_fail_before_the_run(smoke_scene, tmp_path, capsys, damage, message):
    scene = copy_scene(smoke_scene, tmp_path)
    sequence = scene / "seq0"
    if damage == "cx":
        edit_scene_json(sequence, lambda data: data["intrinsics"].update(cx=1e6))
    elif damage == "depth_scale":
        edit_scene_json(sequence, lambda data: data.update(depth_scale=1))
    else:
        for path in (sequence / "depth").glob("*.png"):
            iio.imwrite(path, np.zeros_like(iio.imread(path)))
    code, _, err = reconstruct_cli([sequence, "--out", tmp_path / "run", "--method", "tsdf", "--frames", 3], capsys)
    assert code == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    assert __import__("re").search(message, err), err
    assert not (tmp_path / "run").exists(), "refused before anything was written"


def test_case07_a_run_without_objects_warns(smoke_scene, tmp_path, capsys):
    scene = copy_scene(smoke_scene, tmp_path)
    for path in (scene / "seq0" / "semantic_instance").glob("*.png"):
        iio.imwrite(path, np.zeros_like(iio.imread(path)))
    code, out, err = reconstruct_cli([scene / "seq0", "--out", tmp_path / "run", "--method", "tsdf", "--frames", 2],
                                     capsys)
    assert code == 0 and "warning: no object meshes" in out + err


@pytest.mark.parametrize("flag", ["--checkpoint-every", "--mesh-every"])
def test_case08_negative_intervals_are_rejected(smoke_scene, tmp_path, capsys, flag):
    code, _, err = reconstruct_cli([smoke_scene / "seq0", "--out", tmp_path / "run", "--frames", 2, flag, -1], capsys)
    assert code == 2 and "must be 0 (never) or a positive number of frames, got -1" in err
    assert not (tmp_path / "run").exists()
