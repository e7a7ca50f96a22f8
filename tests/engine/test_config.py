"""The config tree: every setting of a run in config.json, typed merges, kernel-side conversions."""
import dataclasses
import json
import typing

import pytest

import engine.config as config_module
from engine.config import ConfigError, MapperConfig, load_config, to_dict


def _documented_fields(cls) -> set[str]:
    """Fields of a config dataclass followed by a docstring in its source."""
    import ast
    import inspect

    body = ast.parse(inspect.getsource(cls)).body[0].body
    documented = set()
    for statement, following in zip(body, body[1:]):
        if isinstance(statement, ast.AnnAssign) and isinstance(following, ast.Expr) and \
                isinstance(following.value, ast.Constant) and isinstance(following.value.value, str):
            documented.add(statement.target.id)
    return documented


def _sections(cls=MapperConfig):
    hints = typing.get_type_hints(cls)
    yield cls
    for field in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[field.name]):
            yield from _sections(hints[field.name])


def test_every_leaf_setting_has_a_docstring():
    for section in _sections():
        hints = typing.get_type_hints(section)
        leaves = {f.name for f in dataclasses.fields(section) if not dataclasses.is_dataclass(hints[f.name])}
        missing = leaves - _documented_fields(section)
        assert not missing, (section.__name__, sorted(missing))


def test_registration_descriptor_tsdf_and_mapper_constants_are_in_config_json():
    saved = json.loads(json.dumps(to_dict(load_config())))
    registration = saved["priors"]["registration"]
    assert registration["min_fitness"] == 0.8 and registration["ransac_restarts"] == 4
    assert registration["icp_distances_voxels"] == [2.0, 1.0, 0.5] and registration["seed"] == 0
    assert "device" not in registration, "the Warp device follows the backend, it is not a setting"
    assert saved["priors"]["descriptor"]["crop_size"] == 64
    assert saved["tsdf"]["object_voxel_m"] == 0.005 and saved["tsdf"]["box_margin_m"] == 0.02
    assert saved["background"]["cloud_voxel_size_m"] == 0.05 and saved["background"]["cloud_max_voxels"] == 65536
    assert saved["objects"]["pause_loss_range_frac"] == 0.01 and saved["objects"]["cloud_max_voxels"] == 4096
    # A saved config.json loads back to the same config (resume and entries_from_run rely on it).
    assert load_config(saved) == load_config()


def test_tuples_keep_their_element_types_and_lengths():
    config = load_config({"priors": {"registration": {"icp_distances_voxels": [2, 1.5]},
                                     "descriptor": {"background": [0, 0.25, 1]}}})
    assert config.priors.registration.icp_distances_voxels == (2.0, 1.5)
    assert config.priors.descriptor.background == (0.0, 0.25, 1.0)
    with pytest.raises(ConfigError, match=r"priors.descriptor.background: expected a list of 3 values"):
        load_config({"priors": {"descriptor": {"background": [0.5, 0.5]}}})
    with pytest.raises(ConfigError, match=r"model.geometry_hidden\[0\]: expected an integer"):
        load_config({"model": {"geometry_hidden": [64.5]}})


@pytest.mark.parametrize("overrides, message", [
    ({"tsdf": {"object_voxel_m": 0}}, r"config.tsdf: TSDFConfig.object_voxel_m must be positive"),
    ({"tsdf": {"voxel": 1}}, r"config.tsdf.voxel: unknown field"),
    ({"priors": {"registration": {"min_fitness": 1.5}}}, r"priors.registration.min_fitness: must be in \[0, 1\]"),
    ({"priors": {"registration": {"icp_distances_voxels": []}}}, r"priors.registration.icp_distances_voxels"),
    ({"background": {"cloud_voxel_size_m": 0}}, r"background.cloud_voxel_size_m: must be positive"),
    ({"objects": {"cloud_min_component_frac": 2}}, r"objects.cloud_min_component_frac: must be in \[0, 1\]"),
    ({"meshing": {"clip_region": "sphere"}}, r"meshing.clip_region: must be one of cube, box, observed"),
    ({"meshing": {"min_component_area_frac": -0.1}}, r"meshing.min_component_area_frac: must be in \[0, 1\]"),
    ({"meshing": {"clip_margin_m": -0.01}}, r"meshing.clip_margin_m: must be at least 0"),
    ({"meshing": {"refine_max_shift_m": -0.01}}, r"meshing.refine_max_shift_m: must be at least 0"),
    ({"meshing": {"refine_min_cos": 1.5}}, r"meshing.refine_min_cos: must lie in \[-1, 1\]"),
    ({"optim": {"finish_min_steps": -1}}, r"optim.finish_min_steps: must be at least 0"),
    ({"sampling": {"other_object_margin_m": -0.01}}, r"sampling.other_object_margin_m: must be at least 0"),
    ({"meshing": {"support_up": [0, 0, 0]}}, r"meshing.support_up: must be a non-zero direction"),
    ({"meshing": {"support_contact_m": 0}}, r"meshing.support_contact_m: must be positive"),
    ({"meshing": {"support_min_peak_frac": 1.5}}, r"meshing.support_min_peak_frac: must be at most 1"),
    ({"objects": {"cloud_min_component_area_m2": -1}}, r"objects.cloud_min_component_area_m2: must be at least 0"),
    ({"model": {"rendered_depth": "centre"}}, r"model.rendered_depth: must be one of midpoint, sample"),
    ({"objects": {"min_accumulated_pixels": -1}}, r"objects.min_accumulated_pixels: must be 0 \(off\)"),
    ({"objects": {"min_sighting_pixels": 0}}, r"objects.min_sighting_pixels: must be positive"),
    ({"objects": {"min_label_consistent_share": 1.5}}, r"objects.min_label_consistent_share: must lie in \[0, 1\]"),
])
def test_new_sections_are_validated(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config(overrides)


def test_presets_combine_and_paper_faithful_restores_the_paper_extraction():
    default, faithful = load_config(preset="fast"), load_config(preset="fast+paper-faithful")
    assert (default.meshing.clip_region, default.meshing.min_component_area_frac) == ("box", 0.0)
    assert (faithful.meshing.clip_region, faithful.meshing.min_component_area_frac) == ("cube", 0.0)
    assert default.meshing.carve_free_space and not faithful.meshing.carve_free_space
    assert default.meshing.refine_to_depth and not faithful.meshing.refine_to_depth
    assert (default.model.larger_base_resolutions, faithful.model.larger_base_resolutions) == ((32, 48), ())
    assert (default.optim.finish_min_steps, faithful.optim.finish_min_steps) == (100, 0)
    assert default.meshing.cut_at_support and not faithful.meshing.cut_at_support
    assert default.sampling.other_objects_free_space_only and not faithful.sampling.other_objects_free_space_only
    assert (default.objects.min_accumulated_pixels, faithful.objects.min_accumulated_pixels) == (500, 0)
    assert (default.objects.min_label_consistent_share, faithful.objects.min_label_consistent_share) == (0.2, 0.0)
    # Everything else is the fast preset's.
    assert dataclasses.replace(faithful, meshing=default.meshing,
                               objects=dataclasses.replace(faithful.objects, min_accumulated_pixels=500,
                                                           min_label_consistent_share=0.2),
                               model=dataclasses.replace(faithful.model, larger_base_resolutions=(32, 48)),
                               optim=dataclasses.replace(faithful.optim, finish_min_steps=100),
                               sampling=dataclasses.replace(faithful.sampling,
                                                            other_objects_free_space_only=True)) == default
    with pytest.raises(ConfigError, match="unknown preset 'fats'"):
        load_config(preset="fast+fats")


def test_rendered_depth_reaches_every_size_class_and_the_background():
    config = load_config({"model": {"rendered_depth": "midpoint"}})
    specs = config.model.class_specs(config.sampling.samples_per_ray)
    assert len(specs) == 3 and {spec.rendered_depth for spec in specs} == {"midpoint"}
    assert config.background.spec(specs[0]).rendered_depth == "midpoint"
    assert load_config().model.spec(14).rendered_depth == "sample"  # the paper's


def test_kernel_configs_are_built_from_the_config_classes():
    config = load_config(preset="fast")
    adamw = config.optim.adamw()
    assert (adamw.lr_grids, adamw.lr_mlps) == (0.02, 0.002)
    assert adamw.weight_decay_grids == adamw.weight_decay_mlps == config.optim.weight_decay
    loss = config.loss.kernel()
    assert (loss.color_weight, loss.mask_weight, loss.depth_variance_epsilon) == (5.0, 10.0, 1e-4)
    objects, background = config.objects.cloud(), config.background.cloud(config.objects)
    assert (objects.voxel_size, objects.max_voxels, objects.min_mask_pixels) == (0.01, 4096, 100)
    assert (background.voxel_size, background.max_voxels) == (0.05, 65536)
    assert background.box_margin == objects.box_margin == config.objects.box_margin_frac


def test_the_config_module_loads_no_kernel_runtime():
    import subprocess
    import sys

    code = "import sys, engine.config; print(sorted(m for m in ('taichi', 'warp', 'open3d') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=config_module.__file__.rsplit("/engine/", 1)[0]).stdout
    assert out.strip() == "[]"
