"""Issue 14, data loss (cases 1, 2, 3, 12, 13): nothing a user already has is deleted or hidden."""
from __future__ import annotations

import os
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from engine.config import load_config
from engine.run import RunError, reconstruct
from engine.output_folder import read_marker
from tests.reliability.helpers import TOY, copy_scene, reconstruct_cli, tsdf_run

ROOT = Path(__file__).resolve().parents[2]


def _listing(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_size for p in sorted(folder.rglob("*")) if p.is_file()}


def test_case01_out_at_a_scene_folder_is_refused_and_its_gt_meshes_stay(smoke_scene, tmp_path, capsys):
    scene = copy_scene(smoke_scene, tmp_path)
    before = _listing(scene)
    code, _, err = reconstruct_cli([scene / "seq0", "--out", scene, "--method", "tsdf", "--frames", 2], capsys)
    assert code == 2
    assert err.startswith("error: --out ") and "not a priormap run folder" in err and len(err.splitlines()) == 1
    assert _listing(scene) == before, "nothing in the foreign folder changed (not even a lock file)"


def test_case01_foreign_folder_is_refused_even_with_overwrite(smoke_scene, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    code, _, err = reconstruct_cli([smoke_scene / "seq0", "--out", out, "--method", "tsdf", "--frames", 2,
                                    "--overwrite"], capsys)
    assert code == 2 and "not a priormap run folder" in err
    assert (out / "notes.txt").read_text() == "keep me" and sorted(os.listdir(out)) == ["notes.txt"]


def test_case01_forgotten_resume_keeps_the_checkpoint_and_says_how_to_go_on(smoke_scene, tmp_path):
    out = tmp_path / "run"
    config = load_config(preset="fast", checkpoint={"every_n_frames": 2})
    from tests.reliability import helpers

    step = helpers.ResumableBoxes.step

    def dying(self, frame):
        if self.frames == 3:
            raise KeyboardInterrupt("simulated kill")
        return step(self, frame)

    helpers.ResumableBoxes.step = dying
    try:
        with pytest.raises(KeyboardInterrupt):
            reconstruct(smoke_scene / "seq0", out, config=config, method=TOY, frames=6, progress=False)
    finally:
        helpers.ResumableBoxes.step = step
    checkpoint = (out / "checkpoint.npz").read_bytes()
    assert read_marker(out)["status"] == "running" and read_marker(out)["frames_done"] == 2
    with pytest.raises(RunError, match=r"holds a checkpoint .*unfinished.*--resume.*--overwrite"):
        reconstruct(smoke_scene / "seq0", out, config=config, method=TOY, frames=6, progress=False)
    assert (out / "checkpoint.npz").read_bytes() == checkpoint, "the refused run deleted nothing"
    result = reconstruct(smoke_scene / "seq0", out, config=config, method=TOY, frames=6, resume=True,
                         progress=False, log=lambda message: None)
    assert result.frames == 6 and read_marker(out)["status"] == "finished"


def test_case01_a_finished_run_is_replaced_only_with_overwrite(smoke_scene, tmp_path, capsys):
    out = tsdf_run(smoke_scene / "seq0", tmp_path / "run", capsys)
    (out / "eval").mkdir()
    (out / "eval" / "metrics.json").write_text("{}")
    code, _, err = reconstruct_cli([smoke_scene / "seq0", "--out", out, "--method", "tsdf", "--frames", 2], capsys)
    assert code == 2 and "--overwrite" in err and (out / "eval" / "metrics.json").exists()
    tsdf_run(smoke_scene / "seq0", out, capsys, 2, "--overwrite")
    assert not (out / "eval").exists(), "the old run's evaluation went with it"
    assert read_marker(out)["status"] == "finished"


def test_case02_second_add_of_a_name_is_refused_and_the_first_entry_stays(tmp_path):
    from engine.library.store import Library, LibraryError
    from tests.engine.test_library_views import random_entry

    first, second = Library(tmp_path / "lib"), Library(tmp_path / "lib")  # two writers of one folder
    assert "mug_a" not in second  # the second writer's up-front check passes (its fit would start here)
    first.add(random_entry(np.random.default_rng(0)))
    stored = (tmp_path / "lib" / "mug_a" / "arrays.npz").read_bytes()
    with pytest.raises(LibraryError, match="entry exists"):
        second.add(random_entry(np.random.default_rng(1)))  # the existence check runs under the lock
    assert (tmp_path / "lib" / "mug_a" / "arrays.npz").read_bytes() == stored
    assert sorted(os.listdir(tmp_path / "lib")) == ["mug_a"], "no .tmp-*, .trash-* or .lock left"


_HOLDER = textwrap.dedent("""
    import os, sys, time
    from engine import file_lock
    with file_lock.exclusive(sys.argv[1], 0.0, "test"):
        print("held", flush=True)
        while not os.path.exists(sys.argv[2]):
            time.sleep(0.01)
""")


def test_case03_a_second_run_into_a_locked_run_folder_is_refused_naming_the_pid(smoke_scene, tmp_path, capsys):
    out = tsdf_run(smoke_scene / "seq0", tmp_path / "run", capsys)
    before = _listing(out)
    release = tmp_path / "release"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out / ".lock"), str(release)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        code, _, err = reconstruct_cli([smoke_scene / "seq0", "--out", out, "--method", "tsdf", "--frames", 2,
                                        "--overwrite"], capsys)
        assert code == 2 and f"PID {holder.pid}" in err and "run folder" in err, err
        assert _listing(out) == {**before, ".lock": (out / ".lock").stat().st_size}, "the held run was not touched"
    finally:
        release.touch()
        holder.wait(timeout=30)
    tsdf_run(smoke_scene / "seq0", out, capsys, 2, "--overwrite")  # free again once the holder is gone
    assert not (out / ".lock").exists()


def test_case12_killed_writers_temporaries_are_removed_and_every_0_means_no_checkpoint(smoke_scene, tmp_path):
    out = tmp_path / "run"
    config = load_config(preset="fast", checkpoint={"every_n_frames": 0})
    reconstruct(smoke_scene / "seq0", out, config=config, method=TOY, frames=3, progress=False)
    assert not (out / "checkpoint.npz").exists(), "--checkpoint-every 0 means never, not even at the end"
    leftover = out / ".partial-checkpoint.npz.k1ll3d.npz"  # what a kill during a checkpoint write leaves
    leftover.write_bytes(b"\0" * 1000)
    (out / "meshes" / ".partial-obj_1.ply.x.ply").write_bytes(b"half")
    config = load_config(preset="fast", checkpoint={"every_n_frames": 2})
    reconstruct(smoke_scene / "seq0", out, config=config, method=TOY, frames=3, progress=False, overwrite=True)
    assert not leftover.exists() and not list(out.rglob(".partial-*"))
    assert (out / "checkpoint.npz").exists()


def test_case12_too_little_free_space_for_a_checkpoint_is_a_clear_error(smoke_scene, tmp_path, monkeypatch):
    import shutil

    from kernels.common.atomic_io import InsufficientSpace

    from tests.reliability.helpers import ResumableBoxes

    out = tmp_path / "run"
    real, state_dict = shutil.disk_usage, ResumableBoxes.state_dict

    def nearly_full(path):  # room for the small outputs, not for a 2 MB checkpoint
        usage = real(path)
        return usage._replace(free=500_000) if Path(path) == out else usage

    def big_state(self):
        arrays, header = state_dict(self)
        return {**arrays, "weights": np.zeros(2**18)}, header

    monkeypatch.setattr(shutil, "disk_usage", nearly_full)
    monkeypatch.setattr(ResumableBoxes, "state_dict", big_state)
    config = load_config(preset="fast", checkpoint={"every_n_frames": 2})
    with pytest.raises(InsufficientSpace, match=r"not enough free space to write the checkpoint .*MiB free") as info:
        reconstruct(smoke_scene / "seq0", out, config=config, method=TOY, frames=3, progress=False)
    assert info.value.filename.endswith("checkpoint.npz")
    assert not list(out.rglob(".partial-*")), "no temporary file left"


def test_case13_outputs_honour_the_umask(smoke_scene, tmp_path, capsys):
    from engine.library.store import Library
    from tests.engine.test_library_views import random_entry

    previous = os.umask(0o022)
    try:
        out = tsdf_run(smoke_scene / "seq0", tmp_path / "run", capsys)
        Library(tmp_path / "lib").add(random_entry(np.random.default_rng(0)))
    finally:
        os.umask(previous)
    paths = [*out.rglob("*"), *(tmp_path / "lib").rglob("*")]
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in paths}
    for path in paths:
        want = 0o755 if path.is_dir() else 0o644
        assert modes[path.name] == want, (path, oct(modes[path.name]))
