"""Procedural asset library: geometry validity, metric sizes, textures, determinism, user meshes."""
import functools

import imageio.v3 as iio
import numpy as np
import pytest
import trimesh

from scenes.assets import (CATEGORIES, CATEGORY_CLASS_IDS, FURNITURE, ROOM_TEXTURE_SIZE_M, TABLETOP, Asset,
                           load_user_mesh, make_asset, room_textures)

SEEDS = (0, 1, 2)

# Plausible (height, largest footprint side) ranges in metres, per category.
SIZE_RANGES_M = {
    "mug": ((0.07, 0.12), (0.08, 0.15)),
    "bowl": ((0.04, 0.09), (0.12, 0.22)),
    "bottle": ((0.18, 0.32), (0.05, 0.1)),
    "vase": ((0.14, 0.36), (0.06, 0.25)),
    "book": ((0.01, 0.06), (0.16, 0.3)),
    "box": ((0.07, 0.31), (0.07, 0.31)),
    "can": ((0.09, 0.14), (0.05, 0.08)),
    "plant": ((0.12, 0.5), (0.09, 0.35)),
    "toy": ((0.03, 0.16), (0.05, 0.18)),
    "lamp": ((0.35, 0.7), (0.18, 0.34)),
    "chair": ((0.75, 1.0), (0.39, 0.51)),
    "table": ((0.69, 0.79), (0.78, 1.61)),
    "stool": ((0.44, 0.76), (0.25, 0.48)),
    "sofa": ((0.74, 0.91), (1.49, 2.21)),
    "cushion": ((0.09, 0.17), (0.33, 0.51)),
}


@functools.lru_cache(maxsize=None)
def built(category: str, seed: int) -> Asset:
    return make_asset(category, np.random.default_rng(seed))


def test_category_tables_are_consistent():
    assert set(CATEGORIES) == set(SIZE_RANGES_M)
    assert len(CATEGORIES) >= 12
    assert FURNITURE | TABLETOP == set(CATEGORIES) and not FURNITURE & TABLETOP
    assert CATEGORY_CLASS_IDS["background"] == 0
    ids = list(CATEGORY_CLASS_IDS.values())
    assert len(set(ids)) == len(ids)
    for name in (*CATEGORIES, "floor", "wall", "user"):
        assert CATEGORY_CLASS_IDS[name] > 0


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("category", CATEGORIES)
def test_asset_is_a_closed_resting_textured_solid(category, seed):
    asset = built(category, seed)
    mesh = asset.mesh
    assert asset.category == category and asset.name.startswith(category + "_")
    assert mesh.vertices.dtype == np.float64 and len(mesh.faces) <= 20000
    solid = asset.solid()
    assert solid.is_watertight, "closed parts must merge into a watertight surface"
    assert solid.is_winding_consistent
    assert solid.volume > 0, "faces must point outwards"
    assert (solid.area_faces > 1e-12).all(), "no degenerate triangles"
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    assert abs(lo[2]) < 1e-12, "resting on z = 0"
    np.testing.assert_allclose(0.5 * (lo[:2] + hi[:2]), 0.0, atol=1e-12)
    assert asset.uv.shape == (len(mesh.vertices), 2)
    assert asset.uv.min() >= 0.0 and asset.uv.max() <= 1.0
    tex = asset.texture
    assert tex.dtype == np.uint8 and tex.ndim == 3 and tex.shape[2] == 3
    assert tex.reshape(-1, 3).std(axis=0).max() > 5.0, "texture must not be a flat colour"


@pytest.mark.parametrize("category", CATEGORIES)
def test_sizes_are_metric_plausible_and_vary_with_the_seed(category):
    (h_lo, h_hi), (f_lo, f_hi) = SIZE_RANGES_M[category]
    extents = np.array([built(category, seed).extents for seed in SEEDS])
    for x, y, z in extents:
        assert h_lo <= z <= h_hi, f"{category} height {z:.3f} m"
        assert f_lo <= max(x, y) <= f_hi, f"{category} footprint {max(x, y):.3f} m"
    assert np.ptp(extents, axis=0).max() > 0.002, "dimensions must depend on the seed"


@pytest.mark.parametrize("category", CATEGORIES)
def test_textures_are_smooth_at_the_pixel_scale(category):
    """Features span several texels: neighbouring pixels differ far less than the image varies
    (white noise would give a neighbour difference of ~1.1 standard deviations)."""
    tex = built(category, 0).texture.astype(np.float64)
    neighbour = np.abs(np.diff(tex, axis=1)).mean()
    assert neighbour < 0.5 * tex.std()


def test_same_seed_same_bytes_different_seed_different_asset():
    for category in CATEGORIES:
        a = built(category, 0)
        b = make_asset(category, np.random.default_rng(0))
        assert a is not b and a.name == b.name
        assert a.mesh.vertices.tobytes() == b.mesh.vertices.tobytes()
        assert a.mesh.faces.tobytes() == b.mesh.faces.tobytes()
        assert a.uv.tobytes() == b.uv.tobytes() and a.texture.tobytes() == b.texture.tobytes()
        c = built(category, 1)
        assert c.mesh.vertices.shape != a.mesh.vertices.shape or not np.array_equal(c.mesh.vertices, a.mesh.vertices)
        assert c.texture.shape != a.texture.shape or not np.array_equal(c.texture, a.texture)


def test_unknown_category_lists_the_valid_ones():
    with pytest.raises(ValueError, match="unknown asset category 'spaceship'.*mug.*chair"):
        make_asset("spaceship", np.random.default_rng(0))


@pytest.mark.parametrize("seed", SEEDS)
def test_mug_is_hollow_with_a_handle(seed):
    mug = built("mug", seed)
    x_size, y_size, height = mug.extents
    assert x_size - y_size > 0.015, "the handle sticks out on one side"
    assert mug.solid().body_count == 2, "body and handle"
    radius = 0.5 * y_size
    assert mug.solid().volume < 0.45 * np.pi * radius**2 * height, "the cup is hollow"
    # A vertical line down the body axis passes the rim opening and first meets the inner floor, a
    # few mm up: the highest crossing with any triangle (tested in xy barycentrics) is that floor.
    axis_x = mug.mesh.vertices[:, 0].min() + radius
    tri = mug.mesh.vertices[mug.mesh.faces]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    p = np.array([axis_x + 1.3e-4, 0.7e-4])  # off any edge of the 64-sided lathe
    den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    ok = np.abs(den) > 1e-15
    w0 = ((b[:, 1] - c[:, 1]) * (p[0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (p[1] - c[:, 1])) / np.where(ok, den, 1)
    w1 = ((c[:, 1] - a[:, 1]) * (p[0] - c[:, 0]) + (a[:, 0] - c[:, 0]) * (p[1] - c[:, 1])) / np.where(ok, den, 1)
    w2 = 1 - w0 - w1
    inside = ok & (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    z = (w0 * a[:, 2] + w1 * b[:, 2] + w2 * c[:, 2])[inside]
    assert len(z) == 2, "the axis crosses the outer bottom and the inner floor only"
    assert abs(z.min()) < 1e-9 and 0.005 < z.max() < 0.01


def test_bowl_is_hollow():
    bowl = built("bowl", 0)
    x_size, _, height = bowl.extents
    assert bowl.solid().volume < 0.3 * np.pi * (0.5 * x_size) ** 2 * height


@pytest.mark.parametrize("seed", SEEDS)
def test_chair_stands_on_four_thin_legs(seed):
    vertices = built("chair", seed).mesh.vertices
    feet = vertices[vertices[:, 2] < 1e-9]
    quadrants = {}
    for x, y, _ in feet:
        quadrants.setdefault((x > 0, y > 0), []).append((x, y))
    assert len(quadrants) == 4
    for points in quadrants.values():
        size = np.ptp(np.array(points), axis=0)
        assert (size >= 0.019).all() and (size <= 0.031).all(), f"leg section {size} m"


def test_room_textures_are_seamless_and_textured():
    for seed in (0, 1):  # seed 0 gives floor tiles, seed 1 floor boards
        textures = room_textures(np.random.default_rng(seed))
        assert set(textures) == {"floor", "wall"}
        for name, tex in textures.items():
            assert tex.dtype == np.uint8 and tex.ndim == 3 and tex.shape[2] == 3
            assert tex.reshape(-1, 3).std(axis=0).max() > 2.0, name
            img = tex.astype(np.float64)
            inside = np.abs(np.diff(img, axis=1)).mean(), np.abs(np.diff(img, axis=0)).mean()
            across = np.abs(img[:, 0] - img[:, -1]).mean(), np.abs(img[0] - img[-1]).mean()
            assert across[0] < 3 * inside[0] + 1 and across[1] < 3 * inside[1] + 1, f"{name} seam"
    assert ROOM_TEXTURE_SIZE_M > 0


# ---------------------------------------------------------------------------------- user meshes


@pytest.mark.parametrize("suffix", [".obj", ".glb"])
def test_user_mesh_round_trip_keeps_uvs_and_texture(tmp_path, suffix):
    original = built("can", 0)
    path = tmp_path / f"my_can{suffix}"
    original.textured_mesh().export(path)
    loaded = load_user_mesh(path)
    assert loaded.category == "user" and loaded.name == "user_my_can"
    np.testing.assert_allclose(loaded.extents, original.extents, atol=1e-6)
    np.testing.assert_allclose(loaded.mesh.area, original.mesh.area, rtol=1e-6)
    assert loaded.texture.shape == original.texture.shape
    assert np.abs(loaded.texture.astype(int) - original.texture).max() <= 1
    # The colour seen at each vertex is the same as in the original.
    def colour_at(asset):
        h, w = asset.texture.shape[:2]
        px = np.clip((asset.uv[:, 0] * w).astype(int), 0, w - 1)
        py = np.clip(((1.0 - asset.uv[:, 1]) * h).astype(int), 0, h - 1)
        return asset.texture[py, px].astype(float).mean(axis=0)
    np.testing.assert_allclose(colour_at(loaded), colour_at(original), atol=2.0)


def test_user_glb_scene_of_several_textured_meshes_merges_into_one_asset(tmp_path):
    can, book = built("can", 0).textured_mesh(), built("book", 0).textured_mesh()
    book.apply_translation((0.3, 0.0, 0.0))
    path = tmp_path / "shelf.glb"
    trimesh.Scene([can, book]).export(path)
    asset = load_user_mesh(path)
    np.testing.assert_allclose(asset.mesh.area, can.area + book.area, rtol=1e-6)
    assert asset.extents[0] > 0.3 and asset.texture.reshape(-1, 3).std(axis=0).max() > 5.0


def test_user_ply_vertex_colours_become_a_texture_and_mesh_is_recentred(tmp_path):
    mesh = trimesh.creation.box(extents=(0.2, 0.1, 0.3))
    mesh.apply_translation((5.0, -3.0, 2.0))
    colours = np.tile([[200, 30, 40, 255]], (len(mesh.vertices), 1)).astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=colours)
    path = tmp_path / "red_box.ply"
    mesh.export(path)
    asset = load_user_mesh(path, category="box")
    assert asset.category == "box"
    lo, hi = asset.mesh.vertices.min(axis=0), asset.mesh.vertices.max(axis=0)
    np.testing.assert_allclose(lo, (-0.1, -0.05, 0.0), atol=1e-6)
    np.testing.assert_allclose(hi, (0.1, 0.05, 0.3), atol=1e-6)
    h, w = asset.texture.shape[:2]
    px = (asset.uv[:, 0] * w).astype(int).clip(0, w - 1)
    py = ((1 - asset.uv[:, 1]) * h).astype(int).clip(0, h - 1)
    assert (asset.texture[py, px] == (200, 30, 40)).all()


def test_user_stl_without_colour_gets_default_texture_and_scale(tmp_path):
    path = tmp_path / "part.stl"
    trimesh.creation.icosphere(subdivisions=2, radius=40.0).export(path)  # millimetres
    asset = load_user_mesh(path, scale=0.001)
    np.testing.assert_allclose(asset.extents, 0.08, rtol=0.02)
    assert asset.texture.dtype == np.uint8 and asset.uv.shape == (len(asset.mesh.vertices), 2)
    assert asset.solid().is_watertight


def test_user_texture_path_overrides_the_file_texture(tmp_path):
    path = tmp_path / "mug.obj"
    built("mug", 1).textured_mesh().export(path)
    image = np.zeros((32, 64, 3), np.uint8)
    image[:, 32:] = (10, 200, 30)
    iio.imwrite(tmp_path / "paint.png", image)
    asset = load_user_mesh(path, texture_path=tmp_path / "paint.png")
    assert np.array_equal(asset.texture, image)


def test_user_mesh_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.obj"):
        load_user_mesh(tmp_path / "nothing.obj")
    notes = tmp_path / "notes.txt"
    notes.write_text("not a mesh")
    with pytest.raises(ValueError, match="notes.txt.*unsupported"):
        load_user_mesh(notes)
    garbage = tmp_path / "garbage.obj"
    garbage.write_text("hello, this is not a mesh\n")
    with pytest.raises(ValueError, match="garbage.obj"):
        load_user_mesh(garbage)
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.ply"):
        load_user_mesh(empty)
    binary = tmp_path / "noise.glb"
    binary.write_bytes(np.random.default_rng(0).bytes(256))
    with pytest.raises(ValueError, match="noise.glb"):
        load_user_mesh(binary)
    good = tmp_path / "ok.stl"
    trimesh.creation.box().export(good)
    with pytest.raises(ValueError, match="ok.stl.*category 'floor'"):
        load_user_mesh(good, category="floor")
