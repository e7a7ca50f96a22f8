"""Closed triangle-mesh parts with UV charts, and their merge into one mesh + one texture atlas.

Every builder returns a :class:`Part`: a closed, outward-facing solid whose UVs fill its own chart
[0, 1]^2, plus the metric size of that chart so textures can be painted at physical scale. UV
seams and poles are made of duplicated vertices (one UV per vertex, as MuJoCo needs); merging
vertices by position gives a watertight solid (see ``Asset.solid``).

All parametric surfaces (lathes, tubes, superellipsoids, blobs) go through one grid builder,
:func:`grid_part`: rows of rings, where a ring whose points coincide is a pole closed by a fan.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from .textures import Canvas, to_uint8, value_noise

# A material paints its tile: (canvas) -> float RGB [side, side, 3]. Parts sharing one Material
# object share one atlas tile.
Paint = Callable[[Canvas], np.ndarray]


@dataclasses.dataclass(eq=False)
class Material:
    paint: Paint
    """Paints the tile for a canvas of the chart's physical size."""


@dataclasses.dataclass
class Part:
    vertices: np.ndarray
    """[V, 3] float64, metres."""
    faces: np.ndarray
    """[F, 3] int64, counter-clockwise seen from outside."""
    uv: np.ndarray
    """[V, 2] chart coordinates in [0, 1]."""
    chart_m: tuple[float, float]
    """Metres spanned by the chart along u and v (texture painting scale)."""
    material: Material

    def moved(self, rotation: np.ndarray | None = None, translation=(0.0, 0.0, 0.0)) -> "Part":
        """The part rotated (3x3, proper rotation) about the origin, then translated."""
        v = self.vertices if rotation is None else self.vertices @ np.asarray(rotation).T
        return dataclasses.replace(self, vertices=v + np.asarray(translation, float))


    def with_planar_uv(self) -> "Part":
        """The part textured by a projection from above (u = x, v = y over its bounding box).

        Flat-topped round or cushion-like parts look right this way; wrapped UVs would make the
        pattern converge to a pole at the centre of the top.
        """
        lo, hi = self.vertices[:, :2].min(axis=0), self.vertices[:, :2].max(axis=0)
        uv = np.clip((self.vertices[:, :2] - lo) / (hi - lo), 0.0, 1.0)
        return dataclasses.replace(self, uv=uv, chart_m=(float(hi[0] - lo[0]), float(hi[1] - lo[1])))


def rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _orient_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces of a closed, consistently wound surface, flipped if needed so the volume is positive."""
    return faces if _signed_volume(vertices, faces) > 0 else faces[:, ::-1].copy()


def grid_part(rings: np.ndarray, material: Material, v_coord=None, chart_m=None, periodic_rows=False) -> Part:
    """A closed surface from ``rings[R, C, 3]``: R rows of C points going around.

    Either rows 0 and R-1 are poles (all points equal; sphere topology) or ``periodic_rows`` joins
    the last row back to the first (torus topology). A duplicated column (and row, if periodic)
    carries the u = 1 (v = 1) side of the seam. ``v_coord[R]`` (default: normalised arc length)
    sets v per row; ``chart_m`` defaults to (longest ring length, row path length).
    """
    rings = np.asarray(rings, float)
    if periodic_rows:
        rings = np.concatenate([rings, rings[:1]])
    n_rows, n_cols = rings.shape[:2]
    spread = np.linalg.norm(rings - rings.mean(axis=1, keepdims=True), axis=-1).max(axis=1)
    pole = spread < 1e-12
    if periodic_rows:
        if pole.any():
            raise ValueError("grid_part with periodic rows must have no pole rows")
    elif not (pole[0] and pole[-1]) or pole[1:-1].any():
        raise ValueError("grid_part needs pole rows exactly at both ends")
    row_step = np.linalg.norm(np.diff(rings, axis=0), axis=-1).mean(axis=1)
    arc = np.concatenate([[0.0], np.cumsum(row_step)])
    if v_coord is None:
        v_coord = arc / arc[-1]
    if chart_m is None:
        ring_len = np.linalg.norm(rings - np.roll(rings, 1, axis=1), axis=-1).sum(axis=1)
        chart_m = (float(ring_len.max()), float(arc[-1]))
    grid = np.concatenate([rings, rings[:, :1]], axis=1)
    vertices = grid.reshape(-1, 3)
    u = np.arange(n_cols + 1) / n_cols
    uv = np.stack(np.broadcast_arrays(u[None, :], np.asarray(v_coord, float)[:, None]), axis=-1).reshape(-1, 2)

    stride = n_cols + 1
    j = np.arange(n_cols)
    faces = []
    for i in range(n_rows - 1):
        a, b = i * stride + j, i * stride + j + 1
        c, d = a + stride, b + stride
        if not pole[i + 1]:
            faces.append(np.stack([a, c, d], axis=1))
        if not pole[i]:
            faces.append(np.stack([a, d, b], axis=1))
    faces = np.concatenate(faces).astype(np.int64)
    return Part(vertices, _orient_outward(vertices, faces), np.clip(uv, 0.0, 1.0), chart_m, material)


def lathe(profile_rz, material: Material, segments: int = 48) -> Part:
    """Solid of revolution about z of a profile [(r, z), ...] that starts and ends on the axis (r = 0)."""
    profile = np.asarray(profile_rz, float)
    if profile[0, 0] != 0.0 or profile[-1, 0] != 0.0 or (profile[1:-1, 0] <= 0).any():
        raise ValueError("lathe profile must start and end at r = 0 and stay at r > 0 in between")
    theta = 2.0 * np.pi * np.arange(segments) / segments
    r, z = profile[:, 0:1], profile[:, 1:2]
    rings = np.stack(np.broadcast_arrays(r * np.cos(theta), r * np.sin(theta), z), axis=-1)
    return grid_part(rings, material)


def _shelf_pack(sizes):
    """Origins for rectangles (w, h) packed on shelves into a near-square; returns (origins, width, height)."""
    total = sum(w * h for w, h in sizes)
    width = max(max(w for w, _ in sizes), np.sqrt(total))
    origins = [None] * len(sizes)
    x = y = shelf_h = 0.0
    for k in sorted(range(len(sizes)), key=lambda k: -sizes[k][1]):
        w, h = sizes[k]
        if x + w > width * (1 + 1e-9):
            x, y, shelf_h = 0.0, y + shelf_h, 0.0
        origins[k] = (x, y)
        x, shelf_h = x + w, max(shelf_h, h)
    return origins, width, y + shelf_h


def box(size, material: Material, centre=(0.0, 0.0, 0.0), packed: bool = False) -> Part:
    """An axis-aligned box; its six faces share one chart of uniform metric scale.

    Default chart layout (metres), the unfolded net: the four sides form a band (front -y, right +x,
    back +y, left -x) of width 2(sx + sy) and height sz; bottom and top hang below and above the
    front face — painters can address faces by region (book covers, spines). ``packed`` instead
    shelf-packs the faces into a near-square chart, wasting far fewer texels on flat boards.
    """
    sx, sy, sz = (float(s) for s in size)
    lo = np.asarray(centre, float) - 0.5 * np.array([sx, sy, sz])
    ex, ey, ez = np.diag([sx, sy, sz])
    # (origin, edge along u, edge along v, chart origin in metres); normal = u x v points outward.
    faces_def = [
        (lo, ex, ez, (0.0, sy)),
        (lo + ex, ey, ez, (sx, sy)),
        (lo + ex + ey, -ex, ez, (sx + sy, sy)),
        (lo + ey, -ey, ez, (2 * sx + sy, sy)),
        (lo + ez, ex, ey, (0.0, sy + sz)),
        (lo + ey, ex, -ey, (0.0, 0.0)),
    ]
    width, height = 2 * (sx + sy), sz + 2 * sy
    if packed:
        origins, width, height = _shelf_pack([(np.linalg.norm(du), np.linalg.norm(dv)) for _, du, dv, _ in faces_def])
        faces_def = [(o, du, dv, chart_origin) for (o, du, dv, _), chart_origin in zip(faces_def, origins)]
    vertices, uv, faces = [], [], []
    for k, (origin, du, dv, (cu, cv)) in enumerate(faces_def):
        corners = [origin, origin + du, origin + du + dv, origin + dv]
        lu, lv = np.linalg.norm(du), np.linalg.norm(dv)
        vertices += corners
        uv += [(cu, cv), (cu + lu, cv), (cu + lu, cv + lv), (cu, cv + lv)]
        faces += [(4 * k, 4 * k + 1, 4 * k + 2), (4 * k, 4 * k + 2, 4 * k + 3)]
    uv = np.asarray(uv) / np.array([width, height])
    return Part(np.asarray(vertices), np.asarray(faces, np.int64), uv, (width, height), material)


def lathe_ring(profile_rz, material: Material, segments: int = 48) -> Part:
    """Solid of revolution of a closed profile loop [(r, z), ...] that stays off the axis (a thick ring)."""
    profile = np.asarray(profile_rz, float)
    if (profile[:, 0] <= 0).any():
        raise ValueError("lathe_ring profile must stay at r > 0")
    theta = 2.0 * np.pi * np.arange(segments) / segments
    r, z = profile[:, 0:1], profile[:, 1:2]
    rings = np.stack(np.broadcast_arrays(r * np.cos(theta), r * np.sin(theta), z), axis=-1)
    return grid_part(rings, material, periodic_rows=True)


def cylinder(radius: float, height: float, material: Material, segments: int = 24, z0: float = 0.0) -> Part:
    """An upright solid cylinder from z0 to z0 + height."""
    profile = [(0.0, z0), (radius, z0), (radius, z0 + height), (0.0, z0 + height)]
    return lathe(profile, material, segments)


def tube(path, radii, material: Material, segments: int = 16) -> Part:
    """A capped tube swept along ``path[N, 3]`` with elliptical section ``radii`` = (a, b) or radius.

    The section's frame is parallel-transported along the path, so bent paths do not twist.
    """
    path = np.asarray(path, float)
    a, b = (radii, radii) if np.isscalar(radii) else radii
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    helper = np.array([0.0, 1.0, 0.0]) if abs(tangents[0, 1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    normal = np.cross(helper, tangents[0])
    normal /= np.linalg.norm(normal)
    normals = [normal]
    for t in tangents[1:]:
        n = normals[-1] - t * (normals[-1] @ t)
        normals.append(n / np.linalg.norm(n))
    normals = np.asarray(normals)
    binormals = np.cross(tangents, normals)
    phi = 2.0 * np.pi * np.arange(segments) / segments
    rings = path[:, None, :] + a * np.cos(phi)[None, :, None] * normals[:, None, :] \
        + b * np.sin(phi)[None, :, None] * binormals[:, None, :]
    rings = np.concatenate([path[:1, None, :].repeat(segments, 1), rings, path[-1:, None, :].repeat(segments, 1)])
    return grid_part(rings, material)


def superellipsoid(half_size, exponents, material: Material, rows: int = 24, segments: int = 48,
                   centre=(0.0, 0.0, 0.0)) -> Part:
    """A rounded box-like solid |x/a|^(2/e2) ... ; exponents (e1 vertical, e2 around) < 1 are boxy."""
    ax, ay, az = half_size
    e1, e2 = exponents
    eta = np.linspace(-np.pi / 2, np.pi / 2, rows + 1)[:, None]
    omega = 2.0 * np.pi * np.arange(segments)[None, :] / segments

    def spow(v, e):
        return np.sign(v) * np.abs(v) ** e

    ce, se = spow(np.cos(eta), e1), spow(np.sin(eta), e1)
    ce[0], ce[-1] = 0.0, 0.0
    x = ax * ce * spow(np.cos(omega), e2)
    y = ay * ce * spow(np.sin(omega), e2)
    z = az * np.broadcast_to(se, x.shape)
    rings = np.stack([x, y, z], axis=-1) + np.asarray(centre, float)
    return grid_part(rings, material)


def blob(rng: np.random.Generator, radii, material: Material, roughness: float = 0.25,
         rows: int = 40, segments: int = 64, flat_bottom: float = 0.15) -> Part:
    """An organic, noise-displaced ellipsoid (radii a, b, c) with a flattened base to rest on.

    Displacement is smooth 3D value noise sampled on the unit sphere, so the blob stays star-shaped
    (no self-intersection) for ``roughness`` < 1.
    """
    eta = np.linspace(-np.pi / 2, np.pi / 2, rows + 1)[:, None]
    omega = 2.0 * np.pi * np.arange(segments)[None, :] / segments
    unit = np.stack(np.broadcast_arrays(np.cos(eta) * np.cos(omega), np.cos(eta) * np.sin(omega),
                                        np.sin(eta)), axis=-1)
    unit[0], unit[-1] = (0.0, 0.0, -1.0), (0.0, 0.0, 1.0)
    cells = 4
    coarse = value_noise(rng, (unit + 1.0) * 0.5 * cells, (cells + 2,) * 3)
    fine = value_noise(rng, (unit + 1.0) * cells, (2 * cells + 2,) * 3)
    radial = 1.0 + roughness * ((coarse - 0.5) * 1.5 + (fine - 0.5) * 0.5)
    points = unit * radial[..., None] * np.asarray(radii, float)
    floor = points[..., 2].min() * (1.0 - flat_bottom)
    points[..., 2] = np.maximum(points[..., 2], floor)
    points[0] = (0.0, 0.0, floor)
    return grid_part(points, material)


def place_on_ground(vertices: np.ndarray) -> np.ndarray:
    """Translate so the bounding box's bottom face is centred at the origin (z up, resting on z = 0)."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    offset = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]])
    return vertices - offset


def tile_side(chart_m, texel_m: float, lo: int = 64, hi: int = 512) -> int:
    """Power-of-two tile size giving about ``texel_m`` metres per pixel, clamped to [lo, hi]."""
    want = max(chart_m) / texel_m
    return int(np.clip(2 ** int(np.ceil(np.log2(max(want, 1.0)))), lo, hi))


def merge_parts(parts: list[Part], texel_m: float = 0.0015, pad: int = 4):
    """Merge parts into one vertex/face/uv set and paint one atlas with a tile per material.

    Tiles are square, all the same size, laid out on a grid; each chart is inset by ``pad``
    edge-replicated pixels so bilinear filtering and mipmaps do not bleed between tiles.
    Returns (vertices, faces, uv, texture uint8).
    """
    materials: list[Material] = []
    for part in parts:
        if all(part.material is not m for m in materials):
            materials.append(part.material)
    chart = {id(m): np.max([p.chart_m for p in parts if p.material is m], axis=0) for m in materials}
    side = max(tile_side(chart[id(m)], texel_m) for m in materials)
    cols = int(np.ceil(np.sqrt(len(materials))))
    rows = int(np.ceil(len(materials) / cols))
    atlas = np.full((rows * side, cols * side, 3), 128, np.uint8)
    inner = side - 2 * pad
    slot = {}
    for k, m in enumerate(materials):
        r, c = divmod(k, cols)
        canvas = Canvas(float(chart[id(m)][0]), float(chart[id(m)][1]), inner)
        tile = np.pad(to_uint8(m.paint(canvas)), ((pad, pad), (pad, pad), (0, 0)), mode="edge")
        atlas[r * side:(r + 1) * side, c * side:(c + 1) * side] = tile
        slot[id(m)] = (c * side + pad, (rows - 1 - r) * side + pad)  # pixel origin, v from the bottom
    vertices, faces, uvs, offset = [], [], [], 0
    for part in parts:
        x0, y0 = slot[id(part.material)]
        # A part smaller than its material's chart uses the matching corner of the tile, so every
        # part of one material shows the pattern at the same metric scale.
        fraction = np.asarray(part.chart_m, float) / chart[id(part.material)]
        uvs.append(np.stack([(x0 + part.uv[:, 0] * fraction[0] * inner) / atlas.shape[1],
                             (y0 + part.uv[:, 1] * fraction[1] * inner) / atlas.shape[0]], axis=1))
        vertices.append(part.vertices)
        faces.append(part.faces + offset)
        offset += len(part.vertices)
    return np.concatenate(vertices), np.concatenate(faces), np.concatenate(uvs), atlas
