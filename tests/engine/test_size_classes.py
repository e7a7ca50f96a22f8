"""Size classes (engine/size_classes.py): the class rule, its config, and the mapper's one training
launch per class in use whatever the number of objects (no training: ModelGroup.step is counted)."""
import types

import numpy as np
import pytest

from engine.config import ConfigError, load_config
from engine.size_classes import class_state_key, finest_cell, size_class_for

# Small grids keep the mapper's arrays tiny; the class rule only reads resolutions.
SMALL_MODEL = {"grid_base_resolution": 4, "larger_base_resolutions": [8, 12], "finest_cell_m": 0.05}


def test_an_object_takes_the_smallest_class_whose_finest_cell_is_fine_enough_and_never_moves_down():
    specs = load_config().model.class_specs(14)
    assert [spec.resolutions for spec in specs] == [(16, 24, 36), (32, 48, 72), (48, 72, 108)]
    lower = np.zeros(3)
    # The cube's side is the box's longest side; 36 vertices per side = 35 cells.
    assert finest_cell(specs[0], lower, [0.35, 0.1, 0.2]) == pytest.approx(0.01)
    assert size_class_for(specs, lower, [0.12, 0.1, 0.08], 0.01) == 0       # a mug: 3.4 mm cells
    assert size_class_for(specs, lower, [0.35, 0.1, 0.2], 0.01) == 0        # exactly 1 cm
    assert size_class_for(specs, lower, [0.36, 0.1, 0.2], 0.01) == 1        # 1.03 cm in class 0
    assert size_class_for(specs, lower, [0.9, 0.6, 0.75], 0.01) == 2        # a table: 8.4 mm in class 2
    assert size_class_for(specs, lower, [3.0, 1.0, 1.0], 0.01) == 2         # too large for all: the largest
    assert size_class_for(specs, lower, [0.12, 0.1, 0.08], 0.01, current=1) == 1  # never down
    assert size_class_for(specs[:1], lower, [3.0, 1.0, 1.0], 0.01) == 0     # one class (the paper)
    assert (class_state_key(0), class_state_key(2)) == ("objects", "objects_class2")


def test_paper_faithful_has_one_class_and_the_classes_are_validated():
    assert len(load_config(preset="fast+paper-faithful").model.class_specs(14)) == 1
    assert len(load_config(preset="fast").model.class_specs(14)) == 3
    for model, field in (({"larger_base_resolutions": [48, 32]}, "larger_base_resolutions"),
                         ({"larger_base_resolutions": [16]}, "larger_base_resolutions"),
                         ({"finest_cell_m": 0.0}, "finest_cell_m")):
        with pytest.raises(ConfigError, match=f"model.{field}"):
            load_config(model=model)


@pytest.fixture(scope="module")
def mapper():
    from engine.backend import select
    from engine.mapper import Mapper
    from kernels.common.camera import Intrinsics

    config = load_config(preset="fast", model=SMALL_MODEL, background={"enabled": False})
    intrinsics = Intrinsics(20.0, 20.0, 15.5, 11.5, 32, 24)
    return Mapper(config, intrinsics, 24, 32, warp_device=select(config.backend).warp_device)


def _add_object(mapper, instance_id, extent_m):
    from engine.objects import ObjectRecord

    record = ObjectRecord(instance_id=instance_id, slot=0, created_frame=0, lower=np.zeros(3),
                          upper=np.full(3, float(extent_m)))
    record.size_class = mapper._size_class(record.lower, record.upper)
    record.slot = mapper._free_slot(record.size_class)
    mapper.records[instance_id] = record
    models = mapper.class_group(record.size_class).models
    models.initialise([record.slot], seed=instance_id)
    models.set_transforms([record.slot], record.world_to_cube()[None])
    return record


def _sorted_records(mapper):
    return sorted(mapper.records.values(), key=lambda r: (r.size_class, r.slot))


def test_one_training_launch_per_size_class_in_use_whatever_the_object_count(mapper, monkeypatch):
    from engine import training

    calls = []

    def counting_step(group, slots, ids, loss, optimiser, draw=None, rays=None):
        calls.append((group.spec.grid_base_resolution, sorted(ids)))
        return training.StepLosses(ids, types.SimpleNamespace(to_numpy=lambda: np.zeros((len(ids), 4))))

    monkeypatch.setattr(training.ModelGroup, "step", counting_step)
    # finest_cell_m 5 cm: cells of 4, 8, 12 -> finest 9, 18, 27 vertices: <= 0.4 m class 0, <= 0.85 m class 1.
    for instance_id, extent in ((1, 0.1), (2, 0.2), (3, 0.3), (4, 0.8)):
        _add_object(mapper, instance_id, extent)
    assert [mapper.records[i].size_class for i in (1, 2, 3, 4)] == [0, 0, 0, 1]
    mapper._optimise(0, 0, _sorted_records(mapper), read_losses=True)
    assert calls == [(4, [1, 2, 3]), (8, [4])]
    for instance_id, extent in ((5, 0.15), (6, 0.25), (7, 0.35), (8, 0.05), (9, 1.2)):
        _add_object(mapper, instance_id, extent)
    calls.clear()
    mapper._optimise(0, 1, _sorted_records(mapper), read_losses=True)
    assert calls == [(4, [1, 2, 3, 5, 6, 7, 8]), (8, [4]), (12, [9])]
    # Rows are per class, distinct, the lowest free ones.
    slots = {c: sorted(r.slot for r in mapper.records.values() if r.size_class == c) for c in (0, 1, 2)}
    assert slots == {0: list(range(7)), 1: [0], 2: [0]}


def test_growth_past_a_class_moves_the_object_up_into_a_free_row(mapper):
    record = mapper.records[2]  # class 0, 0.2 m
    old_slot = record.slot
    before = mapper.class_group(0).models.get_object(old_slot)
    mapper._grow([record], [(record.lower, np.full(3, 0.6))], frame_index=3)
    assert (record.size_class, record.slot) == (1, 1)   # class 1 row 0 holds object 4
    after = mapper.class_group(1).models.get_object(record.slot)
    for name in ("mlp_geometry", "mlp_color", "step"):
        np.testing.assert_array_equal(after[name], before[name])
    np.testing.assert_allclose(after["world_to_cube"], record.world_to_cube(), rtol=1e-6)
    # A box that shrinks back keeps the class; the freed row goes to the next object of class 0.
    mapper._grow([record], [(record.lower, np.full(3, 0.2))], frame_index=4)
    assert record.size_class == 1
    assert _add_object(mapper, 10, 0.1).slot == old_slot


def test_a_checkpoint_holds_every_class_and_the_class_of_every_object(mapper):
    from engine import checkpoint
    from engine.backend import select
    from engine.mapper import Mapper

    arrays, header = mapper.state_dict()
    assert {"objects", "objects_class1", "objects_class2"} <= set(arrays)
    restored = Mapper(mapper.config, mapper.intrinsics, 24, 32, warp_device=select("cpu").warp_device)
    restored.load_state_dict(arrays, header)
    assert {i: (r.size_class, r.slot) for i, r in restored.records.items()} == \
        {i: (r.size_class, r.slot) for i, r in mapper.records.items()}
    for size_class, group in mapper.object_groups.items():
        want, got = group.models.state_dict(), restored.class_group(size_class).models.state_dict()
        for name in want:
            np.testing.assert_array_equal(got[name], want[name], err_msg=f"class {size_class} {name}")
    # A checkpoint written before size classes existed (records without the field) reads as class 0.
    old_header = dict(header, records=[{k: v for k, v in row.items() if k != "size_class"}
                                       for row in header["records"]])
    restored.load_state_dict({k: v for k, v in arrays.items() if not k.startswith("objects_class")}, old_header)
    assert {r.size_class for r in restored.records.values()} == {0}
    assert checkpoint.flatten(arrays)  # the tree flattens into .npz names (class keys have no '/')
