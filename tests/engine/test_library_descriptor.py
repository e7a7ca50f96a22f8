"""Retrieval descriptor: view robustness, background and crop invariance, retrieval filters, CLIP errors."""
from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from engine.library.descriptor import (DEFAULT_THRESHOLD, DescriptorConfig, DescriptorUnavailable,
                                       HandcraftedDescriptor, average_descriptors, crop_object, descriptor_kind,
                                       make_descriptor, retrieve)
from engine.library.store import Library
from engine.library.views import RaycastRenderer
from kernels.common.camera import look_at
from scenes.assets import make_asset
from tests.engine.test_library_views import INTRINSICS, random_entry

CENTRE = np.array([0.0, 0.0, 0.05])


def pose(azimuth_deg: float, distance: float, elevation_deg: float) -> np.ndarray:
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return look_at(CENTRE + distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]), CENTRE)


def views(category: str, seed: int, poses):
    asset = make_asset(category, np.random.default_rng(seed))
    renderer = RaycastRenderer()
    renderer.add(asset.mesh, 1, uv=asset.uv, texture=asset.texture)
    return [renderer.render(p, INTRINSICS) for p in poses]


@pytest.fixture(scope="module")
def rendered():
    return {
        "mug_a": views("mug", 3, [pose(0, 0.35, 30), pose(120, 0.5, 15), pose(240, 0.35, 45), pose(60, 0.4, 25)]),
        "mug_b": views("mug", 5, [pose(0, 0.35, 30), pose(180, 0.4, 20)]),
        "bowl": views("bowl", 4, [pose(0, 0.45, 30), pose(200, 0.45, 40)]),
    }


def describe(view, descriptor=HandcraftedDescriptor()):
    return descriptor.describe(view.rgb, view.instance == 1)


def test_same_object_from_another_view_beats_other_objects(rendered):
    a0, a1 = (describe(v) for v in rendered["mug_a"][:2])
    assert a0.shape == a1.shape and np.isclose(np.linalg.norm(a0), 1.0)
    same = float(a0 @ a1)
    assert same >= DEFAULT_THRESHOLD
    assert same > float(a0 @ describe(rendered["bowl"][0])) + 0.2
    assert same > float(a0 @ describe(rendered["mug_b"][0])) + 0.2


def test_invariant_to_background_and_position_in_frame(rendered):
    view = rendered["mug_a"][0]
    mask = view.instance == 1
    reference = describe(view)
    rng = np.random.default_rng(0)
    for background in (np.zeros(3), np.ones(3), rng.uniform(size=view.rgb.shape)):
        rgb = view.rgb.copy()
        rgb[~mask] = (background[~mask] if np.ndim(background) == 3 else background)
        np.testing.assert_array_equal(HandcraftedDescriptor().describe(rgb, mask), reference)
    # The same pixels pasted at another place of a bigger frame.
    big_rgb = rng.uniform(size=(400, 600, 3)).astype(np.float32)
    big_mask = np.zeros((400, 600), bool)
    big_rgb[123:123 + 240, 217:217 + 320] = view.rgb
    big_mask[123:123 + 240, 217:217 + 320] = mask
    np.testing.assert_allclose(HandcraftedDescriptor().describe(big_rgb, big_mask), reference, atol=1e-12)


def test_crop_replaces_background_and_keeps_partly_visible_objects(rendered):
    view = rendered["mug_a"][0]
    mask = view.instance == 1
    config = DescriptorConfig(crop_size=32, background=(0.25, 0.5, 0.75))
    crop, coverage = crop_object(view.rgb, mask, config)
    assert crop.shape == (32, 32, 3) and coverage.shape == (32, 32)
    np.testing.assert_allclose(crop[coverage == 0], np.broadcast_to([0.25, 0.5, 0.75], crop[coverage == 0].shape),
                               atol=1e-6)
    # An object cut by the image border is still described (crop padded with the background).
    columns = np.nonzero(mask.any(axis=0))[0]
    cut = slice(columns[len(columns) // 2], None)
    partial = HandcraftedDescriptor().describe(view.rgb[:, cut], mask[:, cut])
    assert np.isclose(np.linalg.norm(partial), 1.0)


def test_bad_inputs_are_clear_errors(rendered):
    view = rendered["mug_a"][0]
    with pytest.raises(ValueError, match="fewer than"):
        HandcraftedDescriptor().describe(view.rgb, np.zeros(view.instance.shape, bool))
    with pytest.raises(ValueError, match="mask has shape"):
        HandcraftedDescriptor().describe(view.rgb, view.instance[1:] == 1)
    with pytest.raises(ValueError, match="unknown descriptor backend"):
        make_descriptor("sift")


def test_retrieve_filters_by_category_and_threshold(rendered, tmp_path):
    descriptor = HandcraftedDescriptor()
    rng = np.random.default_rng(0)
    library = Library(tmp_path)
    for name, category in (("mug_a", "mug"), ("mug_b", "mug"), ("bowl", "bowl")):
        stored_views = rendered[name][1:]
        stored = descriptor.describe_views([v.rgb for v in stored_views], [v.instance == 1 for v in stored_views])
        entry = random_entry(rng, name=name, category=category, descriptor=stored)
        entry.descriptor_kind = descriptor.kind
        library.add(entry)
    query = describe(rendered["mug_a"][0])
    everything = retrieve(query, library, "mug", top_k=3, threshold=-1.0, kind=descriptor.kind)
    assert [entry.name for entry, _ in everything] == ["mug_a", "mug_b"]
    assert everything[0][1] > everything[1][1]
    matches = retrieve(query, library, "mug", kind=descriptor.kind)
    assert [entry.name for entry, _ in matches] == ["mug_a"] and matches[0][1] >= DEFAULT_THRESHOLD
    assert retrieve(query, library, "mug", threshold=0.9999, kind=descriptor.kind) == []
    assert [e.name for e, _ in retrieve(query, library, "mug", top_k=1, threshold=-1.0)] == ["mug_a"]
    assert [e.name for e, _ in retrieve(query, library, "bowl", threshold=-1.0)] == ["bowl"]
    assert retrieve(query, library, "chair", threshold=-1.0) == []
    with pytest.warns(UserWarning, match="another descriptor kind"):
        assert retrieve(query, library, "mug", threshold=-1.0, kind="clip-ViT") == []


def test_descriptor_kind_tracks_the_configuration():
    assert descriptor_kind(DescriptorConfig()) == descriptor_kind(DescriptorConfig())
    assert descriptor_kind(DescriptorConfig()) != descriptor_kind(DescriptorConfig(crop_size=96))
    unit = average_descriptors([np.array([1.0, 0.0]), np.array([0.0, 1.0])])
    np.testing.assert_allclose(unit, [np.sqrt(0.5), np.sqrt(0.5)])


def test_clip_backend_errors_are_clear(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "open_clip", None)  # import open_clip -> ImportError
    with pytest.raises(DescriptorUnavailable, match="open_clip"):
        make_descriptor("clip", weights_path=tmp_path / "w.bin")
    with pytest.raises(DescriptorUnavailable, match="weights_path"):
        make_descriptor("clip")
    monkeypatch.setitem(sys.modules, "open_clip", types.ModuleType("open_clip"))
    with pytest.raises(DescriptorUnavailable, match="w.bin not found"):
        make_descriptor("clip", weights_path=tmp_path / "w.bin")


def test_retrieval_study_separates_same_object_from_look_alikes():
    from engine.library.retrieval_study import StudyConfig, retrieval_study

    objects = [(category, asset.mesh, asset.uv, asset.texture)
               for category, asset in (("mug", make_asset("mug", np.random.default_rng(3))),
                                       ("mug", make_asset("mug", np.random.default_rng(5))),
                                       ("can", make_asset("can", np.random.default_rng(4))))]
    study = retrieval_study(objects, StudyConfig(entry_views=3, query_views=2, thresholds=(DEFAULT_THRESHOLD,)))
    assert study["same"]["count"] == 6 and study["other"]["count"] == 4  # the can has no rival
    assert study["rank1"] == 1.0
    assert study["same"]["min"] > study["other"]["max"]
    assert study["thresholds"][DEFAULT_THRESHOLD]["false_accept"] == 0.0
