"""Metrics on analytic meshes whose answers are known in closed form."""
import math

import numpy as np
import pytest
import trimesh

from engine.evaluation.config import EvaluationConfig, completion_ratio_key, threshold_label
from engine.evaluation.metrics import (EvaluationError, MeshVisibility, PreparedGT, mean_metrics, mesh_metrics,
                                       sample_surface, surface_metrics)

RADIUS = 0.1


def sphere(radius=RADIUS):
    return trimesh.creation.icosphere(subdivisions=5, radius=radius)


def latitude_sphere():
    """A sphere of revolution whose equator is a ring of vertices, so its upper half is exactly a hemisphere."""
    polar = np.linspace(0.0, np.pi, 97)
    return trimesh.creation.revolve(np.stack([RADIUS * np.sin(polar), RADIUS * np.cos(polar)], 1), sections=128)


def upper_half(mesh):
    return mesh.submesh([np.flatnonzero(mesh.triangles_center[:, 2] > 0)], append=True)


def test_threshold_keys_carry_units():
    assert [threshold_label(t) for t in (0.005, 0.01, 0.05, 0.0025)] == ["5mm", "1cm", "5cm", "2.5mm"]
    assert completion_ratio_key(0.01) == "cr_1cm_pct"


def test_sphere_against_itself_is_zero_in_both_protocols():
    result = mesh_metrics(sphere(), sphere())
    for protocol in ("surface", "vertex"):
        whole = result[protocol]["whole"]
        assert whole["acc_cm"] < 1e-4 and whole["comp_cm"] < 1e-4
        assert whole["cr_5mm_pct"] == whole["cr_1cm_pct"] == whole["cr_5cm_pct"] == 100.0


def test_sphere_one_millimetre_larger_is_a_tenth_of_a_centimetre():
    result = mesh_metrics(sphere(RADIUS + 0.001), sphere())
    surface, vertex = result["surface"]["whole"], result["vertex"]["whole"]
    # icosphere vertices lie on the sphere: vertex distances are radial, exactly 1 mm
    assert vertex["acc_cm"] == pytest.approx(0.1, abs=1e-9) and vertex["comp_cm"] == pytest.approx(0.1, abs=1e-9)
    # faces sag inwards by <= r (1 - cos(edge/2r)) ~ 2e-3 mm for 5 subdivisions, equal on both spheres
    assert surface["acc_cm"] == pytest.approx(0.1, abs=1e-3) and surface["comp_cm"] == pytest.approx(0.1, abs=1e-3)
    assert surface["cr_5mm_pct"] == 100.0


def test_half_missing_sphere_has_the_analytic_completion_ratio():
    gt = latitude_sphere()
    upper = upper_half(gt)
    assert upper.vertices[:, 2].min() > -1e-12 and upper.area == pytest.approx(gt.area / 2)
    result = mesh_metrics(upper, gt)["surface"]["whole"]
    assert result["acc_cm"] < 1e-4  # everything reconstructed lies on the GT
    for threshold in (0.005, 0.01, 0.05):
        # a lower-hemisphere point at height -h is within t of the rim iff h <= h0 with
        # h0^2 = r^2 - (r - t^2 / 2r)^2; the band of height h0 holds h0 / 2r of the sphere (Archimedes)
        h0 = math.sqrt(RADIUS ** 2 - (RADIUS - threshold ** 2 / (2 * RADIUS)) ** 2)
        expected = 100.0 * (0.5 + h0 / (2 * RADIUS))
        # tolerance: 3 sigma of a share estimated from ~12.5 k samples
        assert result[completion_ratio_key(threshold)] == pytest.approx(expected, abs=1.4)
    # completion: half the mean chord sqrt(2r^2 - 2r sqrt(r^2 - h^2)), h uniform on [0, r] -> 2.761 cm
    chord = lambda h: math.sqrt(2 * RADIUS ** 2 - 2 * RADIUS * math.sqrt(max(RADIUS ** 2 - h ** 2, 0.0)))
    heights = (np.arange(20000) + 0.5) / 20000 * RADIUS
    expected_completion_cm = 100.0 * 0.5 * np.mean([chord(h) for h in heights])
    assert result["comp_cm"] == pytest.approx(expected_completion_cm, rel=0.02)


def test_surface_protocol_is_exact_on_sparse_meshes_where_vertex_protocol_is_not():
    gt = trimesh.creation.box(extents=(0.2, 0.2, 0.2))  # 8 vertices
    vertices, faces = trimesh.remesh.subdivide_to_size(gt.vertices * (0.102 / 0.1), gt.faces, max_edge=0.01)
    reconstruction = trimesh.Trimesh(vertices, faces)  # every face 2 mm outside the GT's
    result = mesh_metrics(reconstruction, gt)
    # 2 mm from each face plane; corners/edges are slightly farther (<= 2 mm * sqrt(3)) over a sliver of area
    assert result["surface"]["whole"]["acc_cm"] == pytest.approx(0.2, abs=0.01)
    assert result["surface"]["whole"]["comp_cm"] == pytest.approx(0.2, abs=0.01)
    assert result["vertex"]["whole"]["acc_cm"] > 3.0  # face-centre vertices are ~10 cm from any GT corner


def test_seen_part_uses_only_seen_gt_for_completion_and_accuracy():
    gt = latitude_sphere()
    upper = upper_half(gt)
    result = mesh_metrics(upper, gt, seen=lambda points: points[:, 2] > 0.0)
    seen, whole = result["surface"]["seen"], result["surface"]["whole"]
    assert seen["comp_cm"] < 0.01 and seen["cr_5mm_pct"] > 99.0  # the hidden half is not asked for
    assert whole["cr_5mm_pct"] < 53.0
    assert 0.45 < seen["n_gt_points"] / whole["n_gt_points"] < 0.55
    # the reconstruction is culled like the GT (ESLAM): its unseen lower half does not count on seen parts
    full = mesh_metrics(gt, gt, seen=lambda points: points[:, 2] > 0.0)
    for protocol in ("surface", "vertex"):
        assert full[protocol]["seen"]["acc_cm"] < 1e-4 and full[protocol]["seen"]["cr_5mm_pct"] == 100.0
    assert 0.45 < full["surface"]["seen"]["n_rec_points"] / full["surface"]["whole"]["n_rec_points"] < 0.55


def test_a_surface_hidden_from_every_frame_affects_whole_but_not_seen_accuracy():
    """A reconstruction with an extra surface where the video never looked (under the object)."""
    gt = latitude_sphere()
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.01))
    hallucinated = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(box.vertices, box.faces, max_edge=0.005))
    hallucinated.apply_translation((0.0, 0.0, -0.13))  # 3 cm under the sphere, never seen
    reconstruction = trimesh.util.concatenate([gt, hallucinated])
    seen = lambda points: points[:, 2] > -0.05
    clean = mesh_metrics(gt, gt, seen=seen)
    extra = mesh_metrics(reconstruction, gt, seen=seen)
    for protocol in ("surface", "vertex"):
        assert extra[protocol]["whole"]["acc_cm"] > clean[protocol]["whole"]["acc_cm"] + 0.1, protocol
        # (the samples differ: their count follows the total area; both are exact up to float32)
        assert extra[protocol]["seen"]["acc_cm"] == pytest.approx(clean[protocol]["seen"]["acc_cm"], abs=1e-4)
        assert extra[protocol]["seen"]["comp_cm"] == pytest.approx(clean[protocol]["seen"]["comp_cm"], abs=1e-4)
    # a seen wrong surface still counts: the same box 1 cm beside the sphere's seen equator
    seen_extra = hallucinated.copy()
    seen_extra.apply_translation((0.0, 0.16, 0.13))
    wrong = mesh_metrics(trimesh.util.concatenate([gt, seen_extra]), gt, seen=seen)
    assert wrong["surface"]["seen"]["acc_cm"] > clean["surface"]["seen"]["acc_cm"] + 0.1


def test_missing_reconstruction_counts_as_incomplete_in_the_mean():
    thresholds = (0.005, 0.01, 0.05)
    perfect = mesh_metrics(sphere(), sphere(), thresholds_m=thresholds)["surface"]["whole"]
    missing = mesh_metrics(None, sphere(), thresholds_m=thresholds)["surface"]["whole"]
    assert missing["acc_cm"] is None and missing["comp_cm"] is None and missing["cr_1cm_pct"] == 0.0
    assert not missing["reconstructed"] and missing["n_gt_points"] > 0
    empty = mesh_metrics(trimesh.Trimesh(), sphere())["vertex"]["whole"]
    assert empty["cr_1cm_pct"] == 0.0 and empty["acc_cm"] is None
    mean = mean_metrics({3: perfect, 7: missing}, thresholds)
    assert mean["cr_1cm_pct"] == pytest.approx(50.0)
    assert mean["acc_cm"] == pytest.approx(perfect["acc_cm"])
    assert (mean["n_objects"], mean["n_reconstructed"], mean["missing_ids"]) == (2, 1, [7])


def test_unseen_object_is_left_out_of_the_seen_mean_and_listed():
    thresholds = (0.01,)
    never_seen = mesh_metrics(sphere(), sphere(), seen=lambda p: np.zeros(len(p), bool),
                              thresholds_m=thresholds)["surface"]
    assert never_seen["seen"]["n_gt_points"] == 0 and never_seen["seen"]["cr_1cm_pct"] is None
    seen = mesh_metrics(sphere(), sphere(), seen=lambda p: np.ones(len(p), bool),
                        thresholds_m=thresholds)["surface"]["seen"]
    mean = mean_metrics({1: seen, 2: never_seen["seen"]}, thresholds)
    assert mean["n_objects"] == 1 and mean["unseen_ids"] == [2] and mean["cr_1cm_pct"] == 100.0


def test_sampling_is_deterministic_and_follows_the_density():
    mesh = sphere()
    a, fa = sample_surface(mesh, 1e5, seed=4, max_points=10 ** 6)
    b, fb = sample_surface(mesh, 1e5, seed=4, max_points=10 ** 6)
    c, _ = sample_surface(mesh, 1e5, seed=5, max_points=10 ** 6)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(fa, fb)
    assert not np.array_equal(a, c)
    assert len(a) == math.ceil(mesh.area * 1e5)
    with pytest.raises(EvaluationError, match="max_points"):
        sample_surface(mesh, 1e9, seed=0, max_points=1000, what="GT object 3")


def test_gt_without_area_is_refused():
    with pytest.raises(EvaluationError, match="GT object 5"):
        PreparedGT.from_mesh(trimesh.Trimesh(), density_per_m2=1e4, max_edge_m=0.01, seed=0, max_points=10,
                             what="GT object 5")


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="tau_object_m"):
        EvaluationConfig(tau_object_m=-0.01)
    with pytest.raises(ValueError, match="frame_stride"):
        EvaluationConfig(frame_stride=0)
    with pytest.raises(ValueError, match="thresholds_m"):
        EvaluationConfig(thresholds_m=(0.01, 0.0))


def test_surface_metrics_whole_only_without_visibility():
    gt = PreparedGT.from_mesh(sphere(), density_per_m2=2e4, max_edge_m=0.02, seed=0, max_points=10 ** 6)
    result = surface_metrics(gt, gt, gt_visibility=None, thresholds_m=(0.01,))
    assert set(result) == {"whole"} and result["whole"]["cr_1cm_pct"] == 100.0
    with pytest.raises(EvaluationError, match="reconstruction's visibility"):
        surface_metrics(gt, gt, gt_visibility=MeshVisibility.everything(gt), thresholds_m=(0.01,))
