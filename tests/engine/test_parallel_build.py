"""`tools/build_library.py meshes --workers 2`: one Ray task per mesh, entries added by this process,
byte-identical to the serial build of the same seed."""
from __future__ import annotations

import json

import pytest

from engine.library.store import ARRAYS_FILE, ENTRY_FILE, Library
from engine.cli.build_library import main as build_library_main

TINY_BUILD = ["--views", "4", "--size", "64", "--steps", "5", "--rays", "128", "--seed", "2", "--no-progress"]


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
    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    assert build_library_main(["meshes", str(smoke_scene), "--out", str(serial), "--workers", "1", *TINY_BUILD]) == 0
    assert not ray.is_initialized()  # the serial build needs no Ray
    capsys.readouterr()
    try:
        assert build_library_main(["meshes", str(smoke_scene), "--out", str(parallel), "--workers", "2", *TINY_BUILD]) == 0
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
    assert build_library_main(["meshes", str(smoke_scene), "--out", str(parallel), "--workers", "2", *TINY_BUILD]) == 2
    assert "exist in" in capsys.readouterr().err
    assert not ray.is_initialized()
