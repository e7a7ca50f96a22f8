"""Library writes are locked: concurrent writers of one name never both succeed, a held lock names its
holder, overwrite races leave no raw OSError and no leftover folders."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from engine.library.store import LOCK_FILE, Library, LibraryError, LibraryLocked
from tests.engine.test_library_views import random_entry

ROOT = Path(__file__).resolve().parents[2]

# One writer process: waits for the start file, adds entry "mug_a" built from seed argv[3], prints
# 'ok' or the LibraryError's message.
_WRITER = textwrap.dedent("""
    import os, sys, time
    import numpy as np
    from engine.library.store import Library, LibraryError
    from tests.engine.test_library_views import random_entry
    root, start, seed, overwrite = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1"
    entry = random_entry(np.random.default_rng(seed))
    library = Library(root)
    while not os.path.exists(start):
        time.sleep(0.005)
    try:
        library.add(entry, overwrite=overwrite)
        print("ok", flush=True)
    except LibraryError as error:
        print(f"error: {error}", flush=True)
""")

# Holds the lock until the release file appears; prints 'held' once it has it.
_HOLDER = textwrap.dedent("""
    import os, sys, time
    from engine.library.store import Library
    library = Library(sys.argv[1])
    with library.writing():
        print("held", flush=True)
        while not os.path.exists(sys.argv[2]):
            time.sleep(0.01)
""")


def _python(script: str, *args) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-c", script, *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _race(tmp_path: Path, writers: int, overwrite: bool) -> list[str]:
    start = tmp_path / "start"
    processes = [_python(_WRITER, tmp_path / "lib", start, seed, int(overwrite)) for seed in range(writers)]
    time.sleep(2.0)  # every writer imported and waiting for the start signal
    start.touch()
    outputs = []
    for process in processes:
        out, err = process.communicate(timeout=120)
        assert process.returncode == 0, err
        outputs.append(out.strip())
    return outputs


def test_two_writers_of_one_name_one_wins_the_other_is_told(tmp_path):
    outputs = _race(tmp_path, writers=4, overwrite=False)
    assert sorted(o == "ok" for o in outputs) == [False, False, False, True], outputs
    assert all("entry exists" in o for o in outputs if o != "ok"), outputs
    winner = outputs.index("ok")
    library = Library(tmp_path / "lib", create=False)
    assert library.verify() == [] and library.names() == ["mug_a"]
    np.testing.assert_array_equal(library.get("mug_a").points, random_entry(np.random.default_rng(winner)).points)
    assert sorted(os.listdir(tmp_path / "lib")) == ["mug_a"]


def test_concurrent_overwrites_leave_one_whole_entry_and_no_leftovers(tmp_path):
    outputs = _race(tmp_path, writers=4, overwrite=True)
    assert outputs == ["ok"] * 4, outputs
    library = Library(tmp_path / "lib", create=False)
    assert library.verify() == []
    points = library.get("mug_a").points
    assert any(np.array_equal(points, random_entry(np.random.default_rng(seed)).points) for seed in range(4))
    assert sorted(os.listdir(tmp_path / "lib")) == ["mug_a"]  # no .trash-*, .tmp-* or .lock


def test_a_held_lock_names_its_holder_and_a_waiting_add_goes_through_after_it(tmp_path):
    library = Library(tmp_path / "lib")
    release = tmp_path / "release"
    holder = _python(_HOLDER, tmp_path / "lib", release)
    assert holder.stdout.readline().strip() == "held", holder.stderr.read()
    with pytest.raises(LibraryLocked, match=f"PID {holder.pid} on "):
        with library.writing(wait_s=0.2):
            pass
    assert library.names() == []
    started = time.monotonic()
    subprocess.Popen(["sh", "-c", f"sleep 1; touch {release}"])
    library.add(random_entry(np.random.default_rng(0)))  # waits for the holder, then adds
    assert time.monotonic() - started > 0.8
    holder.communicate(timeout=30)
    assert library.names() == ["mug_a"] and sorted(os.listdir(tmp_path / "lib")) == ["mug_a"]


def test_a_killed_writers_leftovers_are_removed_by_the_next_writer(tmp_path):
    root = tmp_path / "lib"
    library = Library(root)
    (root / ".tmp-mug_a-dead").mkdir()
    (root / ".trash-mug_a-dead").mkdir()
    (root / LOCK_FILE).write_text("PID 1 on elsewhere since 2026-01-01T00:00:00Z (killed)\n")  # its lock is gone
    library.add(random_entry(np.random.default_rng(0)))
    assert sorted(os.listdir(root)) == ["mug_a"]


def test_the_lock_is_reentrant(tmp_path):
    library = Library(tmp_path / "lib")
    with library.writing():
        library.add(random_entry(np.random.default_rng(0)))  # the same object: no self-deadlock
        library.remove("mug_a")
    assert os.listdir(tmp_path / "lib") == []


def test_a_failed_overwrite_is_a_library_error_and_keeps_the_old_entry(tmp_path, monkeypatch):
    from engine.library import store

    library = Library(tmp_path / "lib")
    library.add(random_entry(np.random.default_rng(0)))
    real_rename = os.rename

    def failing_rename(source, destination):
        if Path(source).name.startswith(".tmp-"):
            raise OSError(28, "No space left on device")
        real_rename(source, destination)

    monkeypatch.setattr(store.os, "rename", failing_rename)
    with pytest.raises(LibraryError, match="mug_a: cannot write the entry \\(No space left on device\\)"):
        library.add(random_entry(np.random.default_rng(1)), overwrite=True)
    monkeypatch.setattr(store.os, "rename", real_rename)
    np.testing.assert_array_equal(Library(tmp_path / "lib").get("mug_a").points,
                                  random_entry(np.random.default_rng(0)).points)
    assert sorted(os.listdir(tmp_path / "lib")) == ["mug_a"]
