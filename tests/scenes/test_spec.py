"""Scene spec parsing: presets are valid, bad specs fail naming the file and the field."""
import json

import pytest

from scenes.spec import PRESET_DIR, SpecError, load_spec


@pytest.mark.parametrize("name,low,high", [("smoke", 3, 3), ("tabletop", 9, 12), ("room", 30, 50),
                                           ("cluster", 10, 10)])
def test_presets_parse_with_expected_object_counts(name, low, high):
    spec = load_spec(name)
    assert low <= len(spec.objects) <= high
    assert len({o.name for o in spec.objects}) == len(spec.objects)
    assert (PRESET_DIR / f"{name}.json").is_file()


def test_counts_expand_to_numbered_names():
    spec = load_spec({"objects": [{"name": "t", "category": "table"}, {"category": "mug", "count": 3, "on": "t"}]})
    assert [o.name for o in spec.objects] == ["t", "mug_1", "mug_2", "mug_3"]
    assert all(o.on == "t" for o in spec.objects[1:])


def write(tmp_path, data, name="bad.json"):
    path = tmp_path / name
    path.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return path


@pytest.mark.parametrize("data,field", [
    ({"objects": [{"category": "spaceship"}]}, "objects[0].category"),
    ({"objects": [{"category": "mug", "on": "table_9"}]}, "objects[0].on"),
    ({"objects": [{"category": "mug", "colour": "red"}]}, "objects[0].colour"),
    ({"objects": [{"category": "mug", "count": 0}]}, "objects[0].count"),
    ({"objects": [{"category": "mug", "position": [1]}]}, "objects[0].position"),
    ({"objects": [{"category": "mug", "yaw_deg": "north"}]}, "objects[0].yaw_deg"),
    ({"objects": [{"category": "mug", "region": [[0, 0], [-1, 1]]}]}, "objects[0].region"),
    ({"objects": [{"mesh": "missing.obj"}]}, "objects[0].mesh"),
    ({"objects": [{"mesh": "x.fbx"}]}, "objects[0].mesh"),
    ({"objects": [{"name": "a", "category": "mug"}, {"name": "a", "category": "bowl"}]}, "objects[1].name"),
    ({"room": {"size": [4, -1]}, "objects": [{"category": "mug"}]}, "room.size[1]"),
    ({"objects": []}, "objects"),
    ({"objects": [{"category": "mug"}], "rearrange": {"move": ["nope"]}}, "rearrange.move[0]"),
    ({"objects": [{"category": "mug"}], "lights": []}, "lights"),
])
def test_bad_specs_name_file_and_field(tmp_path, data, field):
    path = write(tmp_path, data)
    with pytest.raises(SpecError) as error:
        load_spec(path)
    message = str(error.value)
    assert str(path) in message and field in message, message


def test_invalid_json_names_file_and_line(tmp_path):
    path = write(tmp_path, '{"objects": [\n  {"category": "mug",}\n]}')
    with pytest.raises(SpecError, match=r"bad\.json: invalid JSON at line 2"):
        load_spec(path)


def test_unknown_preset_lists_the_known_ones():
    with pytest.raises(SpecError, match="tabletop"):
        load_spec("no_such_preset")


def test_user_mesh_paths_resolve_relative_to_the_spec(tmp_path):
    import trimesh

    (tmp_path / "m").mkdir()
    trimesh.creation.box([0.1, 0.1, 0.1]).export(tmp_path / "m" / "cube.ply")
    spec = load_spec(write(tmp_path, {"objects": [{"mesh": "m/cube.ply", "category": "box", "scale": 2.0}]}, "ok.json"))
    assert spec.objects[0].mesh == (tmp_path / "m" / "cube.ply").resolve()
    assert spec.objects[0].category == "box" and spec.objects[0].scale == 2.0
