"""Library store: bit-exact round trip, checksums, versioning, atomic replace, CLI."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os

import numpy as np
import pytest

from engine.library import cli
from engine.library.store import (ARRAYS_FILE, ENTRY_FILE, FORMAT_VERSION, Library, LibraryEntry, LibraryError,
                                  LibraryWarning, canonical_json)
from kernels.spec import ModelSpec
from tests.engine.test_library_views import SMALL_SPEC, random_entry

ARRAY_FIELDS = ("box_lower", "box_upper", "points", "normals", "fpfh", "keyframe_poses", "descriptor")
MODEL_FIELDS = ("grid_shape", "grid_color", "mlp_geometry", "mlp_color", "object_to_cube")


def assert_same_entry(a: LibraryEntry, b: LibraryEntry) -> None:
    for field in ARRAY_FIELDS:
        x, y = getattr(a, field), getattr(b, field)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), field
    for field in MODEL_FIELDS:
        x, y = getattr(a.model, field), getattr(b.model, field)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), field
    assert a.model.spec == b.model.spec
    for field in ("name", "category", "voxel_size", "fpfh_radius", "keyframe_intrinsics", "descriptor_kind",
                  "provenance"):
        assert getattr(a, field) == getattr(b, field), field


def test_round_trip_is_bit_exact(tmp_path):
    entry = random_entry(np.random.default_rng(0), dtype=np.float32)
    wide = random_entry(np.random.default_rng(1), name="bowl.b-2", category="bowl", dtype=np.float64)
    library = Library(tmp_path / "lib")
    library.add(entry)
    library.add(wide)
    fresh = Library(tmp_path / "lib")  # no cache
    assert fresh.names() == ["bowl.b-2", "mug_a"]
    assert_same_entry(fresh.get("mug_a"), entry)
    assert_same_entry(fresh.get("bowl.b-2"), wide)
    assert [e.name for e in fresh.entries(category="bowl")] == ["bowl.b-2"]
    assert fresh.verify() == []
    # No temporary directories are left behind.
    assert sorted(os.listdir(tmp_path / "lib")) == ["bowl.b-2", "mug_a"]


def test_flipped_byte_is_detected(tmp_path):
    library = Library(tmp_path)
    library.add(random_entry(np.random.default_rng(0), name="good"))
    library.add(random_entry(np.random.default_rng(1), name="bad"))
    library.get("bad")  # cached before the corruption: the cache must notice the file changed
    path = tmp_path / "bad" / ARRAYS_FILE
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.warns(LibraryWarning, match=str(tmp_path / "bad")):
        loaded = library.load_all()
    assert [e.name for e in loaded] == ["good"]
    with pytest.raises(LibraryError, match="checksum mismatch"):
        Library(tmp_path).get("bad")
    assert [name for name, _ in library.verify()] == ["bad"]


def test_edited_metadata_is_detected(tmp_path):
    library = Library(tmp_path)
    library.add(random_entry(np.random.default_rng(0)))
    meta_path = tmp_path / "mug_a" / ENTRY_FILE
    metadata = json.loads(meta_path.read_text())
    metadata["category"] = "bowl"
    meta_path.write_text(json.dumps(metadata))
    with pytest.raises(LibraryError, match="metadata checksum"):
        library.get("mug_a")


def test_other_format_version_is_refused(tmp_path):
    library = Library(tmp_path)
    library.add(random_entry(np.random.default_rng(0)))
    meta_path = tmp_path / "mug_a" / ENTRY_FILE
    metadata = json.loads(meta_path.read_text())
    metadata["format_version"] = FORMAT_VERSION + 1
    # Re-sign it, so only the version can be the reason for refusal.
    checksums = metadata.pop("checksums")
    checksums["metadata_sha256"] = hashlib.sha256(canonical_json(metadata)).hexdigest()
    metadata["checksums"] = checksums
    meta_path.write_text(json.dumps(metadata))
    with pytest.raises(LibraryError, match=f"format version {FORMAT_VERSION + 1}"):
        library.get("mug_a")


def test_add_refuses_to_overwrite_unless_asked_and_remove(tmp_path):
    library = Library(tmp_path)
    first = random_entry(np.random.default_rng(0))
    second = random_entry(np.random.default_rng(1))
    library.add(first)
    with pytest.raises(LibraryError, match="exists"):
        library.add(second)
    assert_same_entry(library.get("mug_a"), first)
    library.add(second, overwrite=True)
    assert_same_entry(library.get("mug_a"), second)
    assert sorted(os.listdir(tmp_path)) == ["mug_a"]
    library.remove("mug_a")
    assert library.names() == [] and os.listdir(tmp_path) == []
    with pytest.raises(LibraryError, match="no such library entry"):
        library.get("mug_a")
    with pytest.raises(LibraryError, match="no such library entry"):
        library.remove("mug_a")


def test_hidden_leftovers_are_not_entries(tmp_path):
    (tmp_path / ".tmp-mug_a-xyz").mkdir()
    assert Library(tmp_path).names() == []


def test_invalid_entries_are_rejected():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="name"):
        random_entry(rng, name="../escape")
    entry = random_entry(rng)
    with pytest.raises(ValueError, match="fpfh"):
        dataclasses.replace(entry, fpfh=entry.fpfh[:, :-1])
    with pytest.raises(ValueError, match="keyframe_poses\\[0\\]"):
        dataclasses.replace(entry, keyframe_poses=entry.keyframe_poses * 2.0)
    with pytest.raises(ValueError, match="grid_shape"):
        dataclasses.replace(entry.model, grid_shape=entry.model.grid_shape[:-1])


def test_world_to_cube_composes_the_registered_pose():
    rng = np.random.default_rng(3)
    entry = random_entry(rng)
    angle = 0.7
    T_world_object = np.eye(4)
    T_world_object[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    T_world_object[:3, 3] = [1.0, -2.0, 0.5]
    x_object = rng.normal(size=(10, 3))
    x_world = x_object @ T_world_object[:3, :3].T + T_world_object[:3, 3]
    expected = x_object @ entry.model.object_to_cube[:, :3].T + entry.model.object_to_cube[:, 3]
    world_to_cube = entry.world_to_cube(T_world_object)
    np.testing.assert_allclose(x_world @ world_to_cube[:, :3].T + world_to_cube[:, 3], expected, atol=1e-12)
    values = entry.model.object_values(world_to_cube)
    assert set(values) == {"grid_shape", "grid_color", "mlp_geometry", "mlp_color", "world_to_cube"}


def test_spec_compatibility():
    entry = random_entry(np.random.default_rng(0))
    entry.model.check_compatible(dataclasses.replace(SMALL_SPEC, samples_per_ray=20))  # sampling does not matter
    with pytest.raises(LibraryError, match="resolutions"):
        entry.model.check_compatible(ModelSpec())


def test_cli_list_show_verify(tmp_path, capsys):
    library = Library(tmp_path)
    library.add(random_entry(np.random.default_rng(0), name="mug_a"))
    library.add(random_entry(np.random.default_rng(1), name="mug_b", points=60, keyframes=4))
    assert cli.main(["list", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "mug_a" in out and "mug_b" in out and "/runs/a#7" in out and "60" in out
    assert cli.main(["show", str(tmp_path), "mug_b"]) == 0
    assert "60 points" in capsys.readouterr().out
    assert cli.main(["verify", str(tmp_path)]) == 0
    path = tmp_path / "mug_b" / ARRAYS_FILE
    path.write_bytes(path.read_bytes()[:-10])
    assert cli.main(["verify", str(tmp_path)]) == 1
    assert "CORRUPT mug_b" in capsys.readouterr().out
    assert cli.main(["list", str(tmp_path)]) == 0
    assert "CORRUPT" in capsys.readouterr().out
    assert cli.main(["list", str(tmp_path / "missing")]) == 1
