"""Procedural household objects and furniture, one builder per category.

Each builder draws its dimensions (realistic, metric) and materials from the caller's generator,
returns closed parts, and :func:`make_asset` merges them into one mesh and one texture atlas. Parts
of one object may touch or interpenetrate slightly at joints (legs into a seat, a handle into a
mug wall) — each part is a closed solid, so the merged surface is closed, with small hidden
faces inside the joints.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from . import textures as tx
from .asset import Asset, make_trimesh
from .geometry import (Material, Part, box, blob, cylinder, lathe, lathe_ring, merge_parts, place_on_ground,
                       rotation_z, superellipsoid, tube)

# Stable semantic class ids (never renumber; append new categories at the end). 0 is background.
CATEGORY_CLASS_IDS: dict[str, int] = {
    "background": 0,
    "floor": 1,
    "wall": 2,
    "ceiling": 3,
    "mug": 4,
    "bowl": 5,
    "bottle": 6,
    "vase": 7,
    "book": 8,
    "box": 9,
    "can": 10,
    "plant": 11,
    "toy": 12,
    "lamp": 13,
    "chair": 14,
    "table": 15,
    "stool": 16,
    "sofa": 17,
    "cushion": 18,
    "user": 19,
}
BACKGROUND_CATEGORIES = frozenset({"background", "floor", "wall", "ceiling"})
TABLETOP = frozenset({"mug", "bowl", "bottle", "vase", "book", "box", "can", "plant", "toy", "lamp"})
FURNITURE = frozenset({"chair", "table", "stool", "sofa", "cushion"})

# Target texel sizes: fine for small objects, coarser (tiles are capped at 512 px) for furniture.
_TEXEL_TABLETOP_M = 0.0012
_TEXEL_FURNITURE_M = 0.003


def _material(rng: np.random.Generator, painter: Callable, *args, **kwargs) -> Material:
    """A material whose paint draws from its own child generator, so painting order cannot matter."""
    seed = int(rng.integers(2**63 - 1))
    return Material(lambda canvas: painter(canvas, np.random.default_rng(seed), *args, **kwargs))


def _resample(points, step: float) -> np.ndarray:
    """A polyline with extra points so no segment is longer than ``step`` (corners are kept)."""
    points = np.asarray(points, float)
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        t = (np.arange(1, n + 1) / n)[:, None]
        out.append(a + t * (b - a))
    return np.concatenate(out)


def _vessel_profile(outer, wall: float, floor_z: float) -> np.ndarray:
    """Lathe profile of a thick-walled open vessel.

    ``outer`` runs from the outer foot edge (r > 0, z = 0) up to the rim; the inner wall is the outer
    one offset inward by ``wall`` down to the inner floor at ``floor_z``; the rim is rounded.
    """
    outer = _resample(outer, 0.004)
    tangent = np.gradient(outer, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    outward = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    inner = outer - wall * outward
    keep = (inner[:, 1] > floor_z + 1e-4) & (inner[:, 0] > 1e-3)
    inner = inner[keep][::-1]
    top_out, top_in = outer[-1], inner[0]
    centre, radius = 0.5 * (top_out + top_in), 0.5 * np.linalg.norm(top_out - top_in)
    angles = np.linspace(0.0, np.pi, 7)[1:-1]
    rim = centre + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    floor = [(inner[-1, 0], floor_z), (0.0, floor_z)]
    return np.concatenate([[(0.0, 0.0)], outer, rim, inner, floor])


def _glaze_or_stripes(rng):
    if rng.random() < 0.7:
        return _material(rng, tx.ceramic)
    colours = [tx.random_colour(rng) for _ in range(rng.integers(2, 4))]
    return _material(rng, tx.stripes, colours)


# ------------------------------------------------------------------------------------ tabletop


def _mug(rng) -> list[Part]:
    height = rng.uniform(0.08, 0.105)
    radius = rng.uniform(0.037, 0.045)
    radius_top = radius * rng.uniform(0.95, 1.08)
    wall = rng.uniform(0.0035, 0.005)
    floor_z = rng.uniform(0.006, 0.009)
    outer = [(radius - 0.004, 0.0), (radius - 0.001, 0.0012), (radius, 0.004), (radius_top, height)]
    glaze = _glaze_or_stripes(rng)
    body = lathe(_vessel_profile(outer, wall, floor_z), glaze, segments=64)

    def wall_r(z):
        return radius + (radius_top - radius) * (z - 0.004) / (height - 0.004)

    z_lo, z_hi = height * rng.uniform(0.2, 0.3), height * rng.uniform(0.72, 0.85)
    reach = rng.uniform(0.022, 0.034)
    boxiness = rng.uniform(0.5, 0.9)
    theta = np.linspace(-np.pi / 2, np.pi / 2, 25)
    z = 0.5 * (z_lo + z_hi) + 0.5 * (z_hi - z_lo) * np.sin(theta)
    x = wall_r(z) + reach * np.abs(np.cos(theta)) ** boxiness
    # Both ends continue horizontally into the middle of the wall, so the handle is anchored inside it.
    x = np.concatenate([[wall_r(z_lo) - wall / 2], x, [wall_r(z_hi) - wall / 2]])
    z = np.concatenate([[z_lo], z, [z_hi]])
    path = np.stack([x, np.zeros_like(x), z], axis=1)
    handle = tube(path, (rng.uniform(0.004, 0.006), rng.uniform(0.006, 0.009)), glaze, segments=16)
    return [body, handle]


def _bowl(rng) -> list[Part]:
    radius = rng.uniform(0.065, 0.1)
    height = rng.uniform(0.045, 0.08)
    foot_r = radius * rng.uniform(0.35, 0.5)
    foot_h = rng.uniform(0.004, 0.008)
    wall = rng.uniform(0.0035, 0.005)
    s = np.linspace(0.0, 1.0, 24)
    curve = np.stack([foot_r + (radius - foot_r) * np.sin(0.5 * np.pi * s),
                      foot_h + (height - foot_h) * (1 - np.cos(0.5 * np.pi * s))], axis=1)
    outer = np.concatenate([[(foot_r, 0.0)], curve])
    return [lathe(_vessel_profile(outer, wall, foot_h + wall), _glaze_or_stripes(rng), segments=64)]


def _bottle(rng) -> list[Part]:
    height = rng.uniform(0.2, 0.3)
    radius = rng.uniform(0.03, 0.045)
    neck_r = rng.uniform(0.011, 0.016)
    cap_h = rng.uniform(0.015, 0.025)
    shoulder_z = height * rng.uniform(0.55, 0.7)
    neck_z = height * rng.uniform(0.78, 0.85)
    s = np.linspace(0.0, 1.0, 12)
    shoulder = np.stack([neck_r + (radius - neck_r) * np.cos(0.5 * np.pi * s) ** 1.5,
                         shoulder_z + (neck_z - shoulder_z) * s], axis=1)
    neck_top = height - cap_h + 0.002  # the neck ends inside the cap
    profile = np.concatenate([[(0.0, 0.0), (radius - 0.004, 0.0), (radius, 0.004)], shoulder,
                              [(neck_r, neck_top), (0.0, neck_top)]])
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(profile, axis=0), axis=1))])
    band = (arc[2] + 0.15 * shoulder_z) / arc[-1], (arc[2] + 0.85 * shoulder_z) / arc[-1]
    glass = tx.random_colour(rng, sat=(0.3, 0.9), val=(0.2, 0.7))
    body = lathe(profile, _material(rng, lambda c, r: tx.label(c, r, tx.metal(c, r, glass), band)), segments=48)
    cap_r = neck_r + rng.uniform(0.0015, 0.003)
    cap = lathe([(0.0, height - cap_h), (cap_r, height - cap_h), (cap_r, height - 0.002),
                 (cap_r - 0.002, height), (0.0, height)], _material(rng, tx.metal), segments=32)
    return [body, cap]


def _vase(rng) -> list[Part]:
    height = rng.uniform(0.15, 0.35)
    base_r = rng.uniform(0.035, 0.06)
    knots_z = np.array([0.0, 0.3, 0.6, 0.85, 1.0]) * height
    knots_r = np.array([base_r, base_r * rng.uniform(1.1, 1.8), base_r * rng.uniform(0.8, 1.5),
                        max(0.016, base_r * rng.uniform(0.4, 0.7)), max(0.02, base_r * rng.uniform(0.6, 1.1))])
    z = np.linspace(0.004, height, 48)
    k = np.clip(np.searchsorted(knots_z, z) - 1, 0, len(knots_z) - 2)
    t = (z - knots_z[k]) / (knots_z[k + 1] - knots_z[k])
    t = 0.5 - 0.5 * np.cos(np.pi * t)  # cosine interpolation: smooth, no overshoot
    r = knots_r[k] + (knots_r[k + 1] - knots_r[k]) * t
    outer = np.concatenate([[(base_r - 0.004, 0.0)], np.stack([r, z], axis=1)])
    wall = rng.uniform(0.004, 0.006)
    profile = _vessel_profile(outer, wall, height * rng.uniform(0.35, 0.6))
    return [lathe(profile, _glaze_or_stripes(rng), segments=56)]


def _paint_book(canvas, rng, size):
    sx, sy, sz = size
    x, y = canvas.xy
    cover = tx.random_colour(rng, sat=(0.3, 0.9), val=(0.2, 0.8))
    rgb = tx.fabric(canvas, rng, cover) if rng.random() < 0.4 else tx._solid(canvas, cover)
    band = (y >= sy) & (y <= sy + sz)
    pages = band & (x < 2 * sx + sy)
    paper = tx.random_colour(rng, hue=(0.1, 0.15), sat=(0.05, 0.2), val=(0.85, 0.97))
    lines = 0.9 + 0.1 * np.sin(2 * np.pi * (y - sy) / canvas.feature(0.003))
    rgb[pages] = paper * lines[pages][:, None]
    front = (y > sy + sz) & (x < sx)
    ink = tx.random_colour(rng, sat=(0.0, 1.0), val=(0.0, 1.0))
    box_lo = (rng.uniform(0.1, 0.2) * sx, sy + sz + rng.uniform(0.5, 0.7) * sy)
    title = tx.glyphs_mask(canvas, rng, box_lo[0], box_lo[1], rng.uniform(0.01, 0.02), rng.integers(5, 12))
    rgb[front & title] = ink
    stripe_y = sy + sz + rng.uniform(0.15, 0.35) * sy
    rgb[front & (np.abs(y - stripe_y) < rng.uniform(0.004, 0.012))] = tx.random_colour(rng)
    spine = band & (x >= 2 * sx + sy)
    spine_title = tx.glyphs_mask(canvas, rng, 2 * sx + sy + 0.2 * sy, sy + 0.25 * sz, 0.5 * sz, rng.integers(4, 10))
    rgb[spine & spine_title] = ink
    return rgb


def _book(rng) -> list[Part]:
    size = (rng.uniform(0.12, 0.22), rng.uniform(0.17, 0.29), rng.uniform(0.012, 0.05))
    return [box(size, _material(rng, _paint_book, size), centre=(0, 0, size[2] / 2))]


def _paint_carton(canvas, rng, size):
    sx, sy, sz = size
    x, y = canvas.xy
    card = tx.random_colour(rng, hue=(0.07, 0.11), sat=(0.35, 0.6), val=(0.5, 0.8))
    rgb = tx._shade(tx._solid(canvas, card), 0.85 + 0.3 * tx.fbm(rng, canvas, 0.01, octaves=3))
    tape = (y > sy + sz) & (x < sx) & (np.abs(y - (1.5 * sy + sz)) < rng.uniform(0.02, 0.03))
    rgb[tape] = tx.random_colour(rng, hue=(0.08, 0.12), sat=(0.2, 0.5), val=(0.7, 0.9))
    ink = tx.random_colour(rng, sat=(0.5, 1.0), val=(0.05, 0.5))
    line_h = min(0.3 * sz, rng.uniform(0.012, 0.025))
    for side_x in (0.1 * sx, sx + sy + 0.1 * sx):
        mask = tx.glyphs_mask(canvas, rng, side_x, sy + 0.6 * sz, line_h, rng.integers(4, 10))
        rgb[mask & (y < sy + sz)] = ink
    if rng.random() < 0.6:
        arrow_x = sx + 0.5 * sy
        rgb[(np.abs(x - arrow_x) < 0.004) & (np.abs(y - sy - 0.5 * sz) < 0.25 * sz)] = ink
    return rgb


def _box(rng) -> list[Part]:
    size = tuple(rng.uniform(0.08, 0.3, size=3))
    return [box(size, _material(rng, _paint_carton, size), centre=(0, 0, size[2] / 2))]


def _can(rng) -> list[Part]:
    height = rng.uniform(0.1, 0.135)
    radius = rng.uniform(0.029, 0.038)
    profile = np.array([(0.0, 0.004), (radius - 0.006, 0.0), (radius - 0.002, 0.0), (radius, 0.006),
                        (radius, height - 0.012), (radius - 0.005, height - 0.003), (radius - 0.005, height),
                        (radius - 0.007, height), (radius - 0.007, height - 0.003), (0.0, height - 0.003)])
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(profile, axis=0), axis=1))])
    band = (arc[3] + 0.003) / arc[-1], (arc[4] - 0.003) / arc[-1]
    tin = tx.random_colour(rng, sat=(0.0, 0.1), val=(0.6, 0.85))
    paint = _material(rng, lambda c, r: tx.label(c, r, tx.metal(c, r, tin), band))
    return [lathe(profile, paint, segments=48)]


def _plant(rng) -> list[Part]:
    pot_h = rng.uniform(0.09, 0.18)
    top_r = rng.uniform(0.05, 0.09)
    bottom_r = top_r * rng.uniform(0.65, 0.85)
    wall = rng.uniform(0.005, 0.008)
    floor_z = rng.uniform(0.008, 0.012)
    outer = [(bottom_r - 0.003, 0.0), (bottom_r, 0.003), (top_r, pot_h)]
    if rng.random() < 0.5:
        pot_material = _material(rng, tx.ceramic)
    else:
        terracotta = tx.random_colour(rng, hue=(0.03, 0.07), sat=(0.5, 0.75), val=(0.5, 0.75))
        pot_material = _material(rng, tx.fabric, terracotta)
    pot = lathe(_vessel_profile(outer, wall, floor_z), pot_material, segments=64)
    soil_z = pot_h * rng.uniform(0.8, 0.9)
    inner_r = bottom_r + (top_r - bottom_r) * soil_z / pot_h - wall + 0.5 * wall  # edge buried in the wall
    soil_colours = [tx.random_colour(rng, hue=(0.05, 0.09), sat=(0.4, 0.7), val=(0.12, 0.35)) for _ in range(3)]
    soil = cylinder(inner_r, soil_z - floor_z + 0.001, _material(rng, tx.speckle, soil_colours),
                    segments=48, z0=floor_z - 0.001)
    radii = (top_r * rng.uniform(1.0, 1.6), top_r * rng.uniform(1.0, 1.6), top_r * rng.uniform(0.9, 1.8))
    bush = blob(rng, radii, _material(rng, tx.foliage), roughness=rng.uniform(0.25, 0.4))
    bush = bush.moved(translation=(0.0, 0.0, soil_z - 0.01 - bush.vertices[:, 2].min()))
    return [pot, soil, bush]


def _toy(rng) -> list[Part]:
    radii = rng.uniform(0.03, 0.065, size=3)
    colours = [tx.random_colour(rng, sat=(0.6, 1.0), val=(0.6, 1.0)) for _ in range(rng.integers(2, 4))]
    paint = _material(rng, tx.speckle, colours) if rng.random() < 0.6 else _material(rng, tx.checker, None,
                                                                                      tuple(colours[:2]))
    part = blob(rng, radii, paint, roughness=rng.uniform(0.15, 0.35), flat_bottom=0.1)
    return [part.moved(rotation_z(rng.uniform(0, 2 * np.pi)))]


def _lamp(rng) -> list[Part]:
    base_r = rng.uniform(0.06, 0.09)
    base_h = rng.uniform(0.02, 0.035)
    pole_r = rng.uniform(0.006, 0.01)
    pole_h = rng.uniform(0.25, 0.4)
    metal_m = _material(rng, tx.metal)
    base = lathe([(0.0, 0.0), (base_r, 0.0), (base_r, base_h * 0.4), (base_r * 0.6, base_h),
                  (0.0, base_h)], metal_m, segments=48)
    pole = cylinder(pole_r, pole_h + 0.002, metal_m, segments=16, z0=base_h - 0.002)
    top = base_h + pole_h
    bulb = superellipsoid((0.03, 0.03, 0.04), (1.0, 1.0), _material(rng, tx.metal, np.array([0.95, 0.93, 0.85])),
                          rows=16, segments=24, centre=(0, 0, top + 0.03))
    shade_bottom_r = rng.uniform(0.1, 0.16)
    shade_top_r = shade_bottom_r * rng.uniform(0.55, 0.85)
    shade_h = rng.uniform(0.14, 0.22)
    shade_z0 = top - 0.25 * shade_h
    t = 0.003
    ring = [(shade_bottom_r, shade_z0), (shade_top_r, shade_z0 + shade_h),
            (shade_top_r - t, shade_z0 + shade_h), (shade_bottom_r - t, shade_z0)]
    cloth = tx.random_colour(rng, sat=(0.05, 0.5), val=(0.6, 0.95))
    shade = lathe_ring(_resample(ring + [ring[0]], 0.01)[:-1], _material(rng, tx.fabric, cloth), segments=64)
    spokes = []
    spoke_z = shade_z0 + shade_h - 0.004
    for k in range(3):
        a = 2 * np.pi * k / 3
        end = (shade_top_r - t / 2) * np.array([np.cos(a), np.sin(a)])
        start = 0.002 * np.array([np.cos(a), np.sin(a)])  # inside the hub, apart from the other spokes
        spokes.append(tube([(start[0], start[1], spoke_z), (end[0], end[1], spoke_z)], 0.0015, metal_m, segments=8))
    # The spokes meet on the axis above the bulb; a small hub joins them to the pole through the bulb.
    hub = cylinder(0.004, spoke_z - top + 0.004, metal_m, segments=12, z0=top - 0.002)
    return [base, pole, bulb, shade, hub] + spokes


# ----------------------------------------------------------------------------------- furniture


def _board(size, material, centre) -> Part:
    return box(size, material, centre=centre, packed=True)


def _legs_at(corners_xy, size_xy, z0, z1, material) -> list[Part]:
    return [_board((size_xy, size_xy, z1 - z0), material, (x, y, 0.5 * (z0 + z1))) for x, y in corners_xy]


def _chair(rng) -> list[Part]:
    width, depth = rng.uniform(0.4, 0.5), rng.uniform(0.4, 0.48)
    seat_h, seat_t = rng.uniform(0.42, 0.48), rng.uniform(0.02, 0.04)
    leg = rng.uniform(0.02, 0.03)
    back_h = rng.uniform(0.35, 0.5)
    frame = _material(rng, tx.wood)
    seat_m = _material(rng, tx.fabric) if rng.random() < 0.5 else frame
    hx, hy = 0.5 * (width - leg), 0.5 * (depth - leg)
    seat_bottom = seat_h - seat_t
    parts = _legs_at([(-hx, -hy), (hx, -hy)], leg, 0.0, seat_bottom + 0.001, frame)
    # Rear legs run on up as the backrest posts.
    parts += _legs_at([(-hx, hy), (hx, hy)], leg, 0.0, seat_h + back_h, frame)
    parts.append(_board((width, depth, seat_t), seat_m, (0, 0, seat_h - 0.5 * seat_t)))
    panel_h = rng.uniform(0.08, 0.2)
    panel_t = rng.uniform(0.012, 0.02)
    inner_w = width - 2 * leg + 0.002
    parts.append(_board((inner_w, panel_t, panel_h), frame, (0, hy, seat_h + back_h - 0.02 - 0.5 * panel_h)))
    for _ in range(rng.integers(0, 3)):  # optional lower slats
        z = seat_h + rng.uniform(0.08, 0.5) * (back_h - panel_h - 0.04)
        parts.append(_board((inner_w, panel_t * 0.8, rng.uniform(0.02, 0.04)), frame, (0, hy, z)))
    if rng.random() < 0.5:  # stretchers between the legs
        z = rng.uniform(0.1, 0.2)
        for x in (-hx, hx):
            parts.append(_board((0.6 * leg, depth - 2 * leg + 0.002, 0.6 * leg), frame, (x, 0, z)))
    return parts


def _table(rng) -> list[Part]:
    height = rng.uniform(0.7, 0.78)
    top_t = rng.uniform(0.025, 0.04)
    wood_m = _material(rng, tx.wood)
    if rng.random() < 0.3:  # round pedestal table
        radius = rng.uniform(0.4, 0.6)
        top = cylinder(radius, top_t, wood_m, segments=64, z0=height - top_t).with_planar_uv()
        column_r = rng.uniform(0.035, 0.06)
        column = cylinder(column_r, height - top_t + 0.002 - 0.02, wood_m, segments=32, z0=0.02)
        foot = lathe([(0.0, 0.0), (radius * 0.55, 0.0), (radius * 0.55, 0.01), (column_r * 1.5, 0.03),
                      (0.0, 0.03)], wood_m, segments=48)
        return [top, column, foot]
    length, width = rng.uniform(0.8, 1.6), rng.uniform(0.6, 0.9)
    leg = rng.uniform(0.04, 0.07)
    inset = rng.uniform(0.02, 0.08)
    leg_m = wood_m if rng.random() < 0.6 else _material(rng, tx.metal)
    hx, hy = 0.5 * length - inset - 0.5 * leg, 0.5 * width - inset - 0.5 * leg
    parts = [_board((length, width, top_t), wood_m, (0, 0, height - 0.5 * top_t))]
    parts += _legs_at([(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)], leg, 0.0, height - top_t + 0.001, leg_m)
    if rng.random() < 0.6:  # apron boards under the top
        apron_h, apron_t = rng.uniform(0.06, 0.1), 0.02
        z = height - top_t - 0.5 * apron_h + 0.0005
        for y in (-hy, hy):
            parts.append(_board((2 * hx - leg + 0.002, apron_t, apron_h), wood_m, (0, y, z)))
        for x in (-hx, hx):
            parts.append(_board((apron_t, 2 * hy - leg + 0.002, apron_h), wood_m, (x, 0, z)))
    return parts


def _stool(rng) -> list[Part]:
    seat_r = rng.uniform(0.15, 0.2)
    seat_t = rng.uniform(0.03, 0.045)
    height = rng.uniform(0.45, 0.75)
    leg_r = rng.uniform(0.011, 0.016)
    n_legs = int(rng.choice([3, 4]))
    wood_m = _material(rng, tx.wood)
    seat_m = wood_m if rng.random() < 0.5 else _material(rng, tx.fabric)
    seat = lathe([(0.0, height - seat_t), (seat_r - 0.01, height - seat_t), (seat_r, height - seat_t + 0.01),
                  (seat_r, height - 0.008), (seat_r - 0.008, height), (0.0, height)], seat_m,
                 segments=64).with_planar_uv()
    top_r, foot_r = 0.65 * seat_r, seat_r * rng.uniform(0.85, 1.15)
    angles = 2 * np.pi * (np.arange(n_legs) + 0.5) / n_legs
    tops = np.stack([top_r * np.cos(angles), top_r * np.sin(angles), np.full(n_legs, height - 0.5 * seat_t)], 1)
    feet = np.stack([foot_r * np.cos(angles), foot_r * np.sin(angles), np.full(n_legs, leg_r)], 1)
    parts = [seat]
    for foot, top in zip(feet, tops):
        axis = (top - foot) / np.linalg.norm(top - foot)
        parts.append(tube([foot - axis * leg_r, top], leg_r, wood_m, segments=16))
    rail_t = rng.uniform(0.25, 0.4)  # footrest rails join neighbouring legs, ends buried in the legs
    rail_points = feet + rail_t * (tops - feet)
    for k in range(n_legs):
        a, b = rail_points[k], rail_points[(k + 1) % n_legs]
        inset = 0.3 * leg_r * (b - a) / np.linalg.norm(b - a)  # ends stay inside the legs but apart
        parts.append(tube([a + inset, b - inset], 0.6 * leg_r, wood_m, segments=12))
    return parts


def _sofa(rng) -> list[Part]:
    width, depth = rng.uniform(1.5, 2.2), rng.uniform(0.8, 0.95)
    foot_h = rng.uniform(0.04, 0.1)
    base_top = foot_h + rng.uniform(0.22, 0.3)
    arm_w, arm_h = rng.uniform(0.12, 0.2), rng.uniform(0.55, 0.68)
    back_t, back_h = rng.uniform(0.15, 0.22), rng.uniform(0.75, 0.9)
    cloth = _material(rng, tx.fabric)
    cushion_cloth = cloth if rng.random() < 0.6 else _material(rng, tx.fabric)
    feet_m = _material(rng, tx.wood)
    inner_w = width - 2 * arm_w
    parts = [_board((inner_w + 0.002, depth - back_t + 0.002, base_top - foot_h), cloth,
                    (0, -0.5 * back_t, 0.5 * (foot_h + base_top))),
             _board((inner_w + 0.002, back_t, back_h - foot_h), cloth,
                    (0, 0.5 * (depth - back_t), 0.5 * (foot_h + back_h)))]
    for side in (-1, 1):
        parts.append(_board((arm_w, depth, arm_h - foot_h), cloth,
                            (side * 0.5 * (width - arm_w), 0, 0.5 * (foot_h + arm_h))))
    for x in (-0.5 * width + 0.05, 0.5 * width - 0.05):
        for y in (-0.5 * depth + 0.05, 0.5 * depth - 0.05):
            parts.append(cylinder(0.02, foot_h + 0.002, feet_m, segments=16).moved(translation=(x, y, 0.0)))
    n_seats = int(rng.integers(2, 4))
    seat_w = inner_w / n_seats
    cushion_h = rng.uniform(0.1, 0.16)
    seat_d = depth - back_t
    for k in range(n_seats):
        cx = -0.5 * inner_w + (k + 0.5) * seat_w
        parts.append(superellipsoid((0.5 * seat_w - 0.005, 0.5 * seat_d - 0.01, 0.5 * cushion_h), (0.3, 0.3),
                                    cushion_cloth, rows=16, segments=32,
                                    centre=(cx, -0.5 * back_t, base_top + 0.5 * cushion_h - 0.005)).with_planar_uv())
    return parts


def _cushion(rng) -> list[Part]:
    half = (rng.uniform(0.17, 0.25), rng.uniform(0.17, 0.25), rng.uniform(0.05, 0.08))
    part = superellipsoid(half, (rng.uniform(0.3, 0.5), rng.uniform(0.2, 0.4)), _material(rng, tx.fabric),
                          rows=24, segments=48).with_planar_uv()
    return [part]


_BUILDERS: dict[str, Callable[[np.random.Generator], list[Part]]] = {
    "mug": _mug, "bowl": _bowl, "bottle": _bottle, "vase": _vase, "book": _book, "box": _box, "can": _can,
    "plant": _plant, "toy": _toy, "lamp": _lamp,
    "chair": _chair, "table": _table, "stool": _stool, "sofa": _sofa, "cushion": _cushion,
}
CATEGORIES: tuple[str, ...] = tuple(_BUILDERS)
assert set(CATEGORIES) == TABLETOP | FURNITURE


def make_asset(category: str, rng: np.random.Generator) -> Asset:
    """A new procedural object of ``category``; the same generator state gives byte-identical output."""
    if category not in _BUILDERS:
        raise ValueError(f"unknown asset category {category!r}; valid: {', '.join(CATEGORIES)}")
    name = f"{category}_{int(rng.integers(10000)):04d}"
    parts = _BUILDERS[category](rng)
    texel = _TEXEL_FURNITURE_M if category in FURNITURE else _TEXEL_TABLETOP_M
    vertices, faces, uv, texture = merge_parts(parts, texel_m=texel)
    return Asset(category, name, make_trimesh(place_on_ground(vertices), faces), uv, texture)
