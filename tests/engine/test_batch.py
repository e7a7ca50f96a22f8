"""Benchmark batches (`engine.benchmarks.batch`, `engine.cluster`): the manifest is checked up front,
tasks run in dependency order with failures as results, a scene is generated once; on local Ray a
worker killed mid-run is retried and resumes from its checkpoint with the uninterrupted result, and a
pair with broken data is a failed row while the others finish."""
from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from engine import cluster
from engine.benchmarks import batch

FRAMES, WIDTH, HEIGHT = 6, 160, 120
# --preset fast with fewer rays and coarser meshes: the test checks resumption, not quality. One size
# class: each worker process (three, with the retry) compiles one kernel set instead of three.
TINY = {"sampling": {"rays_per_object": 256}, "background": {"rays": 256}, "meshing": {"voxel_size_m": 0.02},
        "model": {"larger_base_resolutions": []},
        "optim": {"finish_min_steps": 0}}  # no end-of-stream steps: 6 frames would take ~90 more per object


def _manifest(tmp_path, **changes) -> dict:
    manifest = {"data": str(tmp_path / "data"), "out": str(tmp_path / "out"),
                "scenes": [{"name": "smoke", "preset": "smoke", "frames": FRAMES, "width": WIDTH, "height": HEIGHT}],
                "methods": [{"name": "ours"}, {"name": "tsdf"}],
                "settings": {"preset": "fast", "checkpoint_every": 2, "density": 1}}
    manifest.update(changes)
    return manifest


# ------------------------------------------------------------------------------------ manifest
def test_manifest_plans_every_scene_seed_and_method(tmp_path):
    library = tmp_path / "library"
    from engine.library.store import Library
    from tests.engine.test_library_views import random_entry

    Library(library).add(random_entry(np.random.default_rng(0)))
    manifest = batch.load_manifest(_manifest(
        tmp_path, scenes=[{"name": "smoke", "preset": "smoke", "seeds": [0, 3], "frames": 8, "width": 160,
                           "height": 120, "sequences": 2, "rearranged": True, "sequence": "seq1"},
                          {"name": "given", "dataset": str(tmp_path)}],
        methods=[{"name": "ours"}, {"name": "tsdf", "scenes": ["given"]},
                 {"name": "ours + library", "method": "ours", "library": str(library), "priors": {"mode": "gt"},
                  "config": {"optim": {"steps_per_frame": 1}}, "scenes": ["smoke"]}]))
    keys = [pair.key for pair in manifest.pairs]
    assert keys == ["smoke_seed0 / ours", "smoke_seed0 / ours + library", "smoke_seed3 / ours",
                    "smoke_seed3 / ours + library", "given / ours", "given / tsdf"]
    by_key = {pair.key: pair for pair in manifest.pairs}
    prior = by_key["smoke_seed3 / ours + library"]
    assert prior.config.priors.library == str(library.resolve()) and prior.config.priors.mode == "gt"
    assert prior.config.optim.steps_per_frame == 1 and prior.config.seed == 3  # mapping seed = the scene's
    assert prior.config.checkpoint.every_n_frames == 2 and prior.sequence == "seq1"
    assert prior.run_dir == tmp_path / "out" / "smoke_seed3" / "ours_library"
    assert by_key["given / tsdf"].dataset == tmp_path.resolve()
    folders = {scene: g.folder.name for scene, g in manifest.generations.items()}
    assert folders == {"smoke_seed0": "smoke_160x120_8f_seed0_2seq_rearranged",
                       "smoke_seed3": "smoke_160x120_8f_seed3_2seq_rearranged"}
    # The quality benchmark's folder name for one sequence (existing data is reused).
    assert batch.Generation("tabletop", tmp_path, 60, 0).folder.name == "tabletop_320x240_60f_seed0"


@pytest.mark.parametrize("change, message", [
    ({"scenez": []}, r"manifest: unknown field\(s\) \['scenez'\]"),
    ({"scenes": []}, "manifest.scenes: must be a non-empty list"),
    ({"scenes": [{"name": "a", "preset": "smoke"}]}, r"scenes\[0\].frames: missing"),
    ({"scenes": [{"name": "a", "preset": "nosuch", "frames": 2}]}, r"scenes\[0\].preset: unknown preset 'nosuch'"),
    ({"scenes": [{"name": "a", "frames": 2}]}, r"scenes\[0\]: needs exactly one of preset, spec or dataset"),
    ({"scenes": [{"name": "a", "preset": "smoke", "frames": "8"}]}, r"scenes\[0\].frames: must be a positive integer"),
    ({"scenes": [{"name": "a", "preset": "smoke", "frames": 2, "seeds": [0, "1"]}]},
     r"scenes\[0\].seeds: must be a non-empty list of integers"),
    ({"scenes": [{"name": "a", "preset": "smoke", "frames": 2, "sequence": "seq1"}]},
     r"scenes\[0\].sequence: 'seq1' is not generated"),
    ({"scenes": [{"name": "a", "dataset": "/no/such/folder"}]}, r"scenes\[0\].dataset: /no/such/folder is not a folder"),
    ({"methods": [{"name": "vmap"}]}, r"methods\[0\].method: missing"),
    ({"methods": [{"name": "x", "method": "nerf"}]}, r"methods\[0\].method: must be one of"),
    ({"methods": [{"name": "ours", "config": {"optim": {"stepz": 1}}}]}, r"methods\[0\]: config: .*stepz"),
    ({"methods": [{"name": "ours", "library": "/no/such/library"}]}, r"methods\[0\].library: .*does not exist"),
    ({"methods": [{"name": "tsdf", "priors": {"mode": "gt"}}]}, r"methods\[0\]: library and priors apply to"),
    ({"methods": [{"name": "ours", "scenes": ["elsewhere"]}]}, r"methods\[0\].scenes: unknown scenes \['elsewhere'\]"),
    ({"methods": [{"name": "ours"}, {"name": "ours"}]}, r"methods: names \['ours'\] occur more than once"),
    ({"settings": {"preset": "slow"}}, r"settings.preset: must be 'fast' or 'paper'"),
    ({"resources": {"num_cpus": 0, "num_gpus": 0}}, r"resources: a task needs"),
])
def test_manifest_errors_name_the_field(tmp_path, change, message):
    with pytest.raises(batch.ManifestError, match=message):
        batch.load_manifest(_manifest(tmp_path, **change))


def test_manifest_file_paths_are_taken_from_its_folder(tmp_path, capsys):
    path = tmp_path / "jobs" / "m.json"
    path.parent.mkdir()
    path.write_text(json.dumps(_manifest(tmp_path, data="data", out="out")))
    manifest = batch.load_manifest(path)
    assert manifest.out_dir == tmp_path / "jobs" / "out" and manifest.data_dir == tmp_path / "jobs" / "data"
    path.write_text("{not json")
    assert batch.main([str(path), "--no-progress"]) == 2
    assert f"error: {path}: not readable JSON" in capsys.readouterr().err


# ------------------------------------------------------------------------------- tasks, serially
def _double(x):
    return 2 * x


def _fail(x):
    raise ValueError(f"bad input {x}")


def test_serial_tasks_run_after_their_dependencies_and_failures_travel():
    tasks = [cluster.Task("d", _double, (cluster.After("c"),)), cluster.Task("c", _double, (cluster.After("a"),)),
             cluster.Task("a", _double, (1,)), cluster.Task("bad", _fail, (7,)),
             cluster.Task("after bad", _double, (cluster.After("bad"),))]
    finished = []
    outcomes = cluster.run_tasks(tasks, progress=False, on_outcome=lambda o: finished.append(o.key))
    assert finished == ["a", "c", "d", "bad", "after bad"]
    assert outcomes["d"].ok and outcomes["d"].value == 8 and outcomes["d"].attempts == 1
    assert not outcomes["bad"].ok and outcomes["bad"].error == "ValueError: bad input 7"
    assert "Traceback" in outcomes["bad"].traceback
    assert outcomes["after bad"].error == "needs bad, which failed: ValueError: bad input 7"
    with pytest.raises(ValueError, match="cycle"):
        cluster.run_tasks([cluster.Task("x", _double, (cluster.After("y"),)),
                           cluster.Task("y", _double, (cluster.After("x"),))], progress=False)
    with pytest.raises(ValueError, match="unknown task 'z'"):
        cluster.run_tasks([cluster.Task("x", _double, (cluster.After("z"),))], progress=False)


def test_serial_runs_need_no_ray():
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    script = ("import sys; sys.modules['ray'] = None\n"  # any `import ray` now fails
              "from engine import cluster\n"
              "from engine.benchmarks import batch, quality\n"
              "from engine.library import parallel_build\n"
              "from tests.engine.test_batch import _double\n"
              "outcomes = cluster.run_tasks([cluster.Task('a', _double, (2,))], progress=False)\n"
              "assert outcomes['a'].value == 4\n"
              "try:\n"
              "    cluster.run_tasks([cluster.Task('a', _double, (2,))], workers=2, progress=False)\n"
              "except cluster.ClusterError as error:\n"
              "    print(error)\n")
    done = subprocess.run([sys.executable, "-c", script], cwd=root, capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(root)))
    assert done.returncode == 0, done.stderr
    assert "need Ray: pip install 'priormap[batch]'" in done.stdout


def test_a_scene_is_generated_once_even_when_asked_concurrently(tmp_path, monkeypatch):
    from engine.benchmarks import scene_data

    calls = []

    def fake_generate(source, folder, **kwargs):
        calls.append(folder)
        time.sleep(0.5)  # the other caller arrives while this one generates
        (Path(folder) / "seq0").mkdir(parents=True)
        (Path(folder) / "seq0" / "scene.json").write_text("{}")

    monkeypatch.setattr(scene_data, "generate_scene", fake_generate)
    generation = batch.Generation("smoke", tmp_path, frames=2, seed=0, width=64, height=48)
    messages = []
    threads = [threading.Thread(target=batch.ensure_generated, args=(generation, messages.append)) for _ in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert calls == [generation.folder]
    assert sorted(m.split(" ")[0] for m in messages) == ["generating", "reusing", "reusing"]
    assert os.listdir(tmp_path) == [generation.folder.name]  # the lock file is gone


# ------------------------------------------------------------------------------------ on Ray
@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """The smoke preset at 160x120, 8 frames, in the batch's data layout."""
    data = tmp_path_factory.mktemp("batch_data")
    return batch.ensure_generated(batch.Generation("smoke", data, FRAMES, 0, WIDTH, HEIGHT), log=lambda m: None)


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    # Ray runs its workers at niceness 15: beside the other xdist worker's compiles they starved, and
    # the kill-and-retry test took 400-450 s of a cold `make test` instead of ~90 s alone.
    niceness = os.environ.get("RAY_worker_niceness")
    os.environ["RAY_worker_niceness"] = "0"
    cluster.start_local(num_cpus=2)
    yield ray
    ray.shutdown()
    if niceness is None:
        os.environ.pop("RAY_worker_niceness")
    else:
        os.environ["RAY_worker_niceness"] = niceness


def _kill_after_first_checkpoint(run_dir: Path, task_file: Path, killed: list, stop: threading.Event):
    while not stop.is_set():
        if (run_dir / "checkpoint.npz").is_file() and task_file.is_file():
            pid = json.loads(task_file.read_text())["pid"]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return
        time.sleep(0.05)


@pytest.mark.slow
def test_a_killed_worker_is_retried_and_resumes_to_the_uninterrupted_result(tmp_path, scene, local_ray):
    # Two identical runs at once on the 2 CPUs: one is killed after its first checkpoint (frame 2), the
    # other is the uninterrupted reference.
    manifest = batch.load_manifest(_manifest(
        tmp_path, data=str(scene.parent), methods=[{"name": "killed", "method": "ours"},
                                                   {"name": "reference", "method": "ours"}],
        settings={"preset": "fast", "config": TINY, "checkpoint_every": 2, "density": 1}))
    killed_pair = next(p for p in manifest.pairs if p.method == "killed")
    killed, stop = [], threading.Event()
    killer = threading.Thread(target=_kill_after_first_checkpoint,
                              args=(killed_pair.run_dir, killed_pair.task_file, killed, stop))
    killer.start()
    try:
        summary = batch.run_manifest(manifest, workers=2, progress=False, log=lambda m: None)
    finally:
        stop.set()
        killer.join()
    assert len(killed) == 1
    rows = {row["method"]: row for row in summary["rows"]}
    assert [row["status"] for row in summary["rows"]] == ["ok", "ok"], summary["rows"]
    assert rows["killed"]["attempts"] == 2 and rows["reference"]["attempts"] == 1
    assert not rows["killed"]["worker"].endswith(f":{killed[0]}")
    assert rows["killed"]["resumed_at_frame"] >= 2 and rows["reference"]["resumed_at_frame"] is None
    metric_keys = [key for key, _ in batch.columns(manifest.pairs[0].evaluation.thresholds_m)
                   if key not in ("ms_per_frame", "n_reconstructed")]
    # Equal up to the summation order of float atomics (engine/run.py: a resumed run draws the same numbers).
    for key in metric_keys:
        assert rows["killed"][key] == pytest.approx(rows["reference"][key], rel=0.02, abs=0.05), key
    assert rows["killed"]["n_reconstructed"] == rows["reference"]["n_reconstructed"]
    assert (manifest.out_dir / "batch.md").read_text().count("| smoke |") == 2
    assert "ok (2 attempts)" in (manifest.out_dir / "batch.md").read_text()


@pytest.mark.slow
def test_a_pair_with_broken_data_is_a_failed_row_and_the_others_finish(tmp_path, scene, local_ray):
    broken = tmp_path / "broken"
    shutil.copytree(scene, broken)
    broken = broken / "seq0"
    depth = broken / "depth" / "depth_3.png"
    depth.write_bytes(depth.read_bytes()[:40])  # truncated PNG
    manifest = batch.load_manifest(_manifest(
        tmp_path, scenes=[{"name": "good", "dataset": str(scene / "seq0")}, {"name": "broken", "dataset": str(broken)}],
        methods=[{"name": "tsdf"}]))
    summary = batch.run_manifest(manifest, workers=2, progress=False, log=lambda m: None)
    rows = {row["scene"]: row for row in summary["rows"]}
    assert rows["good"]["status"] == "ok" and rows["good"]["n_reconstructed"] == 3
    assert rows["broken"]["status"] == "failed" and rows["broken"]["attempts"] == 1
    assert rows["broken"]["error"].startswith("DatasetError: ") and "depth_3.png" in rows["broken"]["error"]
    assert summary["means"]["tsdf"]["n_ok"] == 1 and summary["means"]["tsdf"]["n_failed"] == 1
    table = (manifest.out_dir / "batch.md").read_text()
    assert "| broken | tsdf |" in table and "failed: DatasetError" in table
