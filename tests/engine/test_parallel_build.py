"""`tools/build_library.py meshes --workers 2`: one Ray task per mesh, entries added by this process,
byte-identical to the serial build of the same seed."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from engine.library.store import ARRAYS_FILE, ENTRY_FILE, Library
from engine.cli.build_library import main as build_library_main

ROOT = Path(__file__).resolve().parents[2]
TINY_BUILD = ["--views", "4", "--size", "64", "--steps", "5", "--rays", "128", "--seed", "2", "--no-progress"]
TINY_MODEL = {"model": {"grid_levels": 2, "geometry_hidden": [16], "color_hidden": [16, 16]},
              "sampling": {"samples_per_ray": 4}}
"""The test is about the plumbing, not the model: every process that fits (the serial build's and each
Ray worker) builds the fitting kernels, about half as long for this model as for the paper's."""
SERIAL_BUILD = ("import sys; sys.modules['ray'] = None\n"  # any `import ray` now fails
                "from engine.cli.build_library import main\n"
                "sys.exit(main(sys.argv[1:]))\n")


def _comparable(entry_json: str) -> dict:
    """entry.json without what differs between two builds of one entry: the creation time and the
    metadata checksum over it."""
    metadata = json.loads(entry_json)
    metadata["provenance"].pop("created_utc")
    metadata["checksums"].pop("metadata_sha256")
    return metadata


@pytest.mark.slow
def test_parallel_mesh_build_gives_the_serial_builds_bytes(smoke_scene, tmp_path, capsys):
    ray = pytest.importorskip("ray")
    config = tmp_path / "tiny_model.json"
    config.write_text(json.dumps(TINY_MODEL))
    build = [*TINY_BUILD, "--config", str(config)]
    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    # The serial build runs in a process of its own where Ray cannot be imported (it needs no Ray);
    # Taichi writes the kernels it compiled to its offline cache as that process exits, so the Ray
    # workers below load them instead of each compiling them again.
    done = subprocess.run([sys.executable, "-c", SERIAL_BUILD, "meshes", str(smoke_scene), "--out", str(serial),
                           "--workers", "1", *build], cwd=ROOT, capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])))
    assert done.returncode == 0, done.stderr
    try:
        assert build_library_main(["meshes", str(smoke_scene), "--out", str(parallel), "--workers", "2", *build]) == 0
        lines = [line for line in capsys.readouterr().out.splitlines() if "final loss" in line]
    finally:
        ray.shutdown()
    names = Library(serial, create=False).names()
    assert len(names) == 3 and Library(parallel, create=False).names() == names
    assert Library(parallel, create=False).verify() == []
    assert len(lines) == 3 and all("[" in line and ":" in line.split("[")[1] for line in lines), lines  # host:pid
    for name in names:
        assert (parallel / name / ARRAYS_FILE).read_bytes() == (serial / name / ARRAYS_FILE).read_bytes(), name
        assert _comparable((parallel / name / ENTRY_FILE).read_text()) == \
            _comparable((serial / name / ENTRY_FILE).read_text()), name
    # Entries exist now: the parallel build refuses before fitting anything, as the serial one does.
    assert build_library_main(["meshes", str(smoke_scene), "--out", str(parallel), "--workers", "2", *build]) == 2
    assert "exist in" in capsys.readouterr().err
    assert not ray.is_initialized()
