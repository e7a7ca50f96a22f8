"""Procedural textures painted in physical units.

Every pattern is evaluated on a :class:`Canvas`, a pixel grid that knows how many metres it spans,
so feature sizes (wood rings, checker squares, glyphs) are chosen in millimetres and stay
meaningful whatever the object's size. Patterns return float RGB in [0, 1]; :func:`to_uint8`
converts at the end. All randomness comes from the caller's ``numpy.random.Generator``.

Noise lattices wrap around the canvas, so textures tile seamlessly: lathe seams and repeated
floor/wall textures show no discontinuity.
"""
from __future__ import annotations

import colorsys
import dataclasses

import numpy as np

# Metres covered by one repeat of the floor and wall textures returned by room_textures.
ROOM_TEXTURE_SIZE_M = 2.0
ROOM_TEXTURE_SIDE_PX = 1024


@dataclasses.dataclass(frozen=True)
class Canvas:
    """A square pixel grid spanning ``width_m`` x ``height_m`` metres (pixels may be anisotropic)."""

    width_m: float
    """Physical extent along the image x axis (texture u)."""
    height_m: float
    """Physical extent along the image y axis (texture v, v = 0 at the image bottom)."""
    side: int
    """Pixels per side."""

    @property
    def texel_m(self) -> float:
        """The coarser of the two pixel pitches, in metres."""
        return max(self.width_m, self.height_m) / self.side

    def feature(self, size_m: float) -> float:
        """``size_m`` widened to at least 3 texels, so a pattern never degenerates into aliasing noise."""
        return max(float(size_m), 3.0 * self.texel_m)

    @property
    def xy(self) -> tuple[np.ndarray, np.ndarray]:
        """Metric coordinates of pixel centres, [side, side] each; y grows upwards (row 0 is y max)."""
        t = (np.arange(self.side) + 0.5) / self.side
        x = np.broadcast_to(t[None, :] * self.width_m, (self.side, self.side))
        y = np.broadcast_to(t[::-1, None] * self.height_m, (self.side, self.side))
        return x, y


def random_colour(rng: np.random.Generator, hue=None, sat=(0.3, 0.8), val=(0.35, 0.9)) -> np.ndarray:
    """A colour drawn in HSV; ``hue`` is a value or a (lo, hi) range in [0, 1]."""
    if hue is None:
        h = rng.random()
    elif isinstance(hue, tuple):
        h = rng.uniform(*hue) % 1.0
    else:
        h = float(hue)
    return np.array(colorsys.hsv_to_rgb(h, rng.uniform(*sat), rng.uniform(*val)))


def value_noise(rng: np.random.Generator, coords: np.ndarray, cells: tuple[int, ...]) -> np.ndarray:
    """Smooth periodic value noise in [0, 1].

    ``coords[..., d]`` are in lattice-cell units; the lattice has ``cells[d]`` cells per axis and
    wraps, so the noise is periodic with period ``cells[d]``. Any dimension (2D textures, 3D blobs).
    """
    cells = tuple(max(1, int(c)) for c in cells)
    dim = len(cells)
    lattice = rng.random(cells)
    base = np.floor(coords).astype(np.int64)
    frac = coords - base
    weight = frac * frac * (3.0 - 2.0 * frac)
    out = np.zeros(coords.shape[:-1])
    for corner in range(1 << dim):
        bits = [(corner >> d) & 1 for d in range(dim)]
        idx = tuple((base[..., d] + bits[d]) % cells[d] for d in range(dim))
        w = np.ones(coords.shape[:-1])
        for d in range(dim):
            w = w * (weight[..., d] if bits[d] else 1.0 - weight[..., d])
        out += w * lattice[idx]
    return out


def fbm(rng: np.random.Generator, canvas: Canvas, feature_m, octaves: int = 3) -> np.ndarray:
    """Fractal value noise on the canvas, in [0, 1]; ``feature_m`` is the coarsest feature size.

    ``feature_m`` may be a pair (along x, along y) for stretched noise such as wood fibres.
    """
    fx, fy = (feature_m, feature_m) if np.isscalar(feature_m) else feature_m
    x, y = canvas.xy
    total = np.zeros((canvas.side, canvas.side))
    norm = 0.0
    for octave in range(octaves):
        scale = 2.0**octave
        if octave > 0 and min(fx, fy) / scale < 2.0 * canvas.texel_m:
            break  # finer octaves would only alias
        fx, fy = max(fx, 2.0 * canvas.texel_m), max(fy, 2.0 * canvas.texel_m)
        cx = max(1, round(canvas.width_m * scale / fx))
        cy = max(1, round(canvas.height_m * scale / fy))
        coords = np.stack([x / canvas.width_m * cx, y / canvas.height_m * cy], axis=-1)
        amplitude = 0.5**octave
        total += amplitude * value_noise(rng, coords, (cx, cy))
        norm += amplitude
    return total / norm


def _smooth(image: np.ndarray) -> np.ndarray:
    """A [1, 2, 1]/4 separable blur (wrapping) that removes single-pixel aliasing from hard edges."""
    out = image
    for axis in (0, 1):
        out = 0.25 * np.roll(out, 1, axis) + 0.5 * out + 0.25 * np.roll(out, -1, axis)
    return out


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.round(_smooth(rgb) * 255.0), 0, 255).astype(np.uint8)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a * (1.0 - t[..., None]) + b * t[..., None]


def _shade(rgb: np.ndarray, factor: np.ndarray) -> np.ndarray:
    return np.clip(rgb * factor[..., None], 0.0, 1.0)


def _solid(canvas: Canvas, colour: np.ndarray) -> np.ndarray:
    return np.broadcast_to(np.asarray(colour, float), (canvas.side, canvas.side, 3)).copy()


# --------------------------------------------------------------------------------------- patterns


def wood(canvas: Canvas, rng: np.random.Generator, grain_along_y: bool = True) -> np.ndarray:
    """Wood with growth rings (3-7 mm apart) wobbling along the grain and fine fibres."""
    hue = rng.uniform(0.05, 0.11)
    light = random_colour(rng, hue, sat=(0.35, 0.6), val=(0.55, 0.85))
    dark = light * rng.uniform(0.45, 0.7)
    x, y = canvas.xy
    across, along = (x, y) if grain_along_y else (y, x)
    spacing = canvas.feature(rng.uniform(0.003, 0.007))
    # Rings wobble over a few ring spacings across the grain and tens of centimetres along it.
    across_m = max(0.02, 5.0 * spacing)
    long_feature = (across_m, 0.25) if grain_along_y else (0.25, across_m)
    wobble = fbm(rng, canvas, long_feature, octaves=3)
    phase = across / spacing + wobble * rng.uniform(2.0, 5.0)
    rings = (0.5 + 0.5 * np.sin(2.0 * np.pi * phase)) ** 3
    fibre_feature = (0.0025, 0.05) if grain_along_y else (0.05, 0.0025)
    fibres = fbm(rng, canvas, fibre_feature, octaves=2)
    rgb = _mix(light, dark, 0.75 * rings)
    return _shade(rgb, 0.85 + 0.3 * fibres)


def planks(canvas: Canvas, rng: np.random.Generator) -> np.ndarray:
    """Floor boards along x with staggered joints, per-board tint and dark 2 mm gaps (tileable)."""
    rgb = wood(canvas, rng, grain_along_y=False)
    x, y = canvas.xy
    rows = max(1, round(canvas.height_m / rng.uniform(0.1, 0.2)))
    board_w = canvas.height_m / rows
    row = np.minimum((y / board_w).astype(int), rows - 1)
    per_row = max(1, round(canvas.width_m / rng.uniform(0.8, 1.4)))
    board_len = canvas.width_m / per_row
    offsets = rng.random(rows) * board_len
    xs = (x + offsets[row]) % canvas.width_m
    board = row * per_row + np.minimum((xs / board_len).astype(int), per_row - 1)
    tint = rng.uniform(0.8, 1.15, size=rows * per_row)
    rgb = _shade(rgb, tint[board])
    half_gap = 0.001  # gaps straddle the joints, so the texture wraps seamlessly
    in_gap = (np.abs((y + half_gap) % board_w) < 2 * half_gap) | ((xs + half_gap) % board_len < 2 * half_gap)
    rgb[in_gap] *= 0.35
    return rgb


def tiles(canvas: Canvas, rng: np.random.Generator, size_m=None) -> np.ndarray:
    """Square tiles with grout lines and per-tile tint; two-colour checker half of the time."""
    size_m = size_m or rng.uniform(0.15, 0.4)
    x, y = canvas.xy
    n_x = max(1, round(canvas.width_m / size_m))
    n_y = max(1, round(canvas.height_m / size_m))
    tx = np.minimum((x / canvas.width_m * n_x).astype(int), n_x - 1)
    ty = np.minimum((y / canvas.height_m * n_y).astype(int), n_y - 1)
    a = random_colour(rng, sat=(0.05, 0.4), val=(0.5, 0.95))
    b = random_colour(rng, sat=(0.05, 0.4), val=(0.2, 0.7)) if rng.random() < 0.5 else a
    rgb = np.where(((tx + ty) % 2 == 0)[..., None], a, b)
    tint = rng.uniform(0.9, 1.08, size=(n_x, n_y))
    rgb = _shade(rgb, tint[tx, ty] * (0.92 + 0.16 * fbm(rng, canvas, 0.05)))
    grout = 0.004  # centred on the tile joints, so the texture wraps seamlessly
    fx = (x / canvas.width_m * n_x + 0.5 * grout * n_x / canvas.width_m) % 1.0 * (canvas.width_m / n_x)
    fy = (y / canvas.height_m * n_y + 0.5 * grout * n_y / canvas.height_m) % 1.0 * (canvas.height_m / n_y)
    in_grout = (fx < grout) | (fy < grout)
    rgb[in_grout] = random_colour(rng, sat=(0.0, 0.1), val=(0.45, 0.75))
    return rgb


def plaster(canvas: Canvas, rng: np.random.Generator) -> np.ndarray:
    """Painted plaster: a pale paint colour with low-contrast mottling (10 cm) and grain (3 mm)."""
    paint = random_colour(rng, sat=(0.05, 0.35), val=(0.6, 0.95))
    mottle = fbm(rng, canvas, 0.15, octaves=3)
    grain = fbm(rng, canvas, 0.003, octaves=1)
    return _shade(_solid(canvas, paint), 0.85 + 0.2 * mottle + 0.08 * grain)


def checker(canvas: Canvas, rng: np.random.Generator, square_m=None, colours=None) -> np.ndarray:
    square_m = square_m or rng.uniform(0.01, 0.03)
    a, b = colours if colours is not None else (random_colour(rng), random_colour(rng))
    x, y = canvas.xy
    nx = max(1, round(canvas.width_m / square_m))  # integral count keeps the u seam continuous
    cell = (np.floor(x / canvas.width_m * nx) + np.floor(y / square_m)).astype(int)
    return np.where((cell % 2 == 0)[..., None], a, b).astype(float)


def stripes(canvas: Canvas, rng: np.random.Generator, colours, width_m=None, vertical=False):
    """Bands of ``colours`` (cycled), ``width_m`` wide, horizontal (constant v) unless ``vertical``."""
    width_m = width_m or rng.uniform(0.006, 0.02)
    x, y = canvas.xy
    if vertical:
        n = max(1, round(canvas.width_m / width_m))
        band = np.floor(x / canvas.width_m * n).astype(int)
    else:
        band = np.floor(y / width_m).astype(int)
    palette = np.asarray(colours, float)
    return palette[band % len(palette)]


def _stretch(noise: np.ndarray) -> np.ndarray:
    """Noise rescaled to span [0, 1] (fractal sums cluster around 0.5)."""
    return (noise - noise.min()) / max(float(np.ptp(noise)), 1e-12)


def fabric(canvas: Canvas, rng: np.random.Generator, colour=None) -> np.ndarray:
    """Woven fabric: plaid, stripes, two-tone heather or plain, over a 3-5 mm weave and mottling."""
    colour = random_colour(rng) if colour is None else colour
    other = random_colour(rng)
    x, y = canvas.xy
    pitch = canvas.feature(rng.uniform(0.003, 0.005))
    nx = max(1, round(canvas.width_m / pitch))
    ny = max(1, round(canvas.height_m / pitch))
    weave = np.sin(2 * np.pi * x / canvas.width_m * nx) * np.sin(2 * np.pi * y / canvas.height_m * ny)
    speckle = fbm(rng, canvas, 0.002, octaves=1)
    mottle = _stretch(fbm(rng, canvas, 0.08, octaves=2))
    style = rng.random()
    if style < 0.3:
        plaid = stripes(canvas, rng, [colour, other, colour, colour], width_m=rng.uniform(0.01, 0.03))
        plaid_v = stripes(canvas, rng, [colour, other, colour], width_m=rng.uniform(0.01, 0.03), vertical=True)
        rgb = 0.5 * (plaid + plaid_v)
    elif style < 0.55:
        rgb = stripes(canvas, rng, [colour, other], width_m=rng.uniform(0.01, 0.04), vertical=rng.random() < 0.5)
    elif style < 0.8:
        heather = _stretch(fbm(rng, canvas, rng.uniform(0.01, 0.03), octaves=3))
        rgb = _mix(colour, 0.5 * (colour + other), heather)
    else:
        rgb = _solid(canvas, colour)
    return _shade(rgb, 0.75 + 0.12 * weave + 0.15 * speckle + 0.2 * mottle)


def ceramic(canvas: Canvas, rng: np.random.Generator) -> np.ndarray:
    """Glazed ceramic: base glaze with subtle noise, decorated with bands, dots or a checker."""
    glaze = random_colour(rng, sat=(0.1, 0.7), val=(0.5, 0.95))
    accent = random_colour(rng, sat=(0.4, 0.9), val=(0.25, 0.8))
    x, y = canvas.xy
    rgb = _solid(canvas, glaze)
    style = rng.integers(4)
    if style == 0:  # a few horizontal bands
        centres = rng.uniform(0.2, 0.9, size=rng.integers(1, 4)) * canvas.height_m
        for c in centres:
            half = rng.uniform(0.003, 0.008)
            rgb[np.abs(y - c) < half] = accent
    elif style == 1:  # polka dots on a periodic lattice
        n = max(2, round(canvas.width_m / rng.uniform(0.015, 0.03)))
        pitch = canvas.width_m / n
        dx = (x % pitch) - pitch / 2
        dy = (y % pitch) - pitch / 2
        rgb[dx * dx + dy * dy < (0.3 * pitch) ** 2] = accent
    elif style == 2:
        rgb = checker(canvas, rng, colours=(glaze, accent))
    else:  # two-tone dip glaze with a wavy boundary
        wave = fbm(rng, canvas, (0.03, 1.0), octaves=2)
        level = canvas.height_m * (rng.uniform(0.3, 0.6) + 0.15 * (wave - 0.5))
        rgb[y < level] = accent
    return _shade(rgb, 0.9 + 0.15 * fbm(rng, canvas, 0.02, octaves=2))


def glyphs_mask(canvas: Canvas, rng: np.random.Generator, x0, y0, height_m, n_chars) -> np.ndarray:
    """Boolean mask of a line of random letter-like 5x7 glyphs starting at (x0, y0), ``height_m`` tall."""
    alphabet = rng.random((12, 7, 5)) < 0.45
    alphabet[:, :, 2] |= rng.random((12, 7)) < 0.5  # a central stroke makes them read as letters
    text = rng.integers(0, len(alphabet), size=n_chars)
    spaces = rng.random(n_chars) < 0.15
    x, y = canvas.xy
    dot = max(height_m / 7.0, 1.5 * canvas.texel_m)
    gx = np.floor((x - x0) / dot).astype(int)
    gy = np.floor((y - y0) / dot).astype(int)
    char = gx // 6
    col = gx % 6
    inside = (gx >= 0) & (char < n_chars) & (col < 5) & (gy >= 0) & (gy < 7)
    char_c = np.clip(char, 0, n_chars - 1)
    lit = alphabet[text[char_c], 6 - np.clip(gy, 0, 6), np.clip(col, 0, 4)]
    return inside & lit & ~spaces[char_c]


def label(canvas: Canvas, rng: np.random.Generator, background: np.ndarray, band=(0.25, 0.75)) -> np.ndarray:
    """A printed label: a coloured band (fraction ``band`` of the height) with blocks and glyph lines."""
    x, y = canvas.xy
    rgb = background.copy()
    lo, hi = band[0] * canvas.height_m, band[1] * canvas.height_m
    paper = random_colour(rng, sat=(0.0, 0.9), val=(0.6, 1.0))
    in_band = (y >= lo) & (y <= hi)
    rgb[in_band] = paper
    ink = random_colour(rng, sat=(0.5, 1.0), val=(0.1, 0.6))
    for _ in range(rng.integers(2, 5)):  # colour blocks
        w = rng.uniform(0.1, 0.35) * canvas.width_m
        h = rng.uniform(0.15, 0.4) * (hi - lo)
        bx = rng.uniform(0, canvas.width_m - w)
        by = rng.uniform(lo, hi - h)
        rgb[(x >= bx) & (x < bx + w) & (y >= by) & (y < by + h)] = random_colour(rng, sat=(0.5, 1.0))
    line_h = min(0.4 * (hi - lo), rng.uniform(0.008, 0.02))
    n_lines = max(1, int((hi - lo) // (1.6 * line_h)) - 0)
    for line in range(min(n_lines, 3)):
        y0 = hi - (line + 1) * 1.5 * line_h
        n_chars = max(1, int(canvas.width_m * rng.uniform(0.3, 0.8) / (line_h * 6 / 7)))
        x0 = rng.uniform(0.02, 0.2) * canvas.width_m
        rgb[glyphs_mask(canvas, rng, x0, y0, line_h, n_chars)] = ink
    return rgb


def metal(canvas: Canvas, rng: np.random.Generator, colour=None) -> np.ndarray:
    """Brushed metal: streaks along x and a soft vertical gradient."""
    colour = random_colour(rng, sat=(0.0, 0.15), val=(0.55, 0.85)) if colour is None else colour
    streaks = fbm(rng, canvas, (0.1, 0.003), octaves=2)
    _, y = canvas.xy
    return _shade(_solid(canvas, colour), 0.8 + 0.25 * streaks + 0.1 * y / max(canvas.height_m, 1e-9))


def foliage(canvas: Canvas, rng: np.random.Generator) -> np.ndarray:
    """Leafy greens: several noise octaves (5 mm - 4 cm) between dark and light leaf colours."""
    dark = random_colour(rng, (0.22, 0.36), sat=(0.5, 0.9), val=(0.15, 0.35))
    light = random_colour(rng, (0.18, 0.33), sat=(0.4, 0.8), val=(0.45, 0.8))
    leaves = fbm(rng, canvas, 0.04, octaves=4)
    return _mix(dark, light, np.clip((leaves - 0.3) * 2.5, 0, 1))


def speckle(canvas: Canvas, rng: np.random.Generator, colours) -> np.ndarray:
    """Patches of several colours (cells 1-3 cm) — toy-like plastic or terrazzo."""
    palette = np.asarray(colours, float)
    noise = fbm(rng, canvas, rng.uniform(0.01, 0.03), octaves=2)
    levels = np.clip((noise * len(palette) * 1.6 - 0.3 * len(palette)).astype(int), 0, len(palette) - 1)
    return palette[levels]


def room_textures(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Seamless floor (boards or tiles) and wall (painted plaster) textures, uint8 [H, W, 3].

    Each covers ``ROOM_TEXTURE_SIZE_M`` metres per repeat, so a plane of L metres needs a texture
    repeat of L / ROOM_TEXTURE_SIZE_M.
    """
    canvas = Canvas(ROOM_TEXTURE_SIZE_M, ROOM_TEXTURE_SIZE_M, ROOM_TEXTURE_SIDE_PX)
    floor = planks(canvas, rng) if rng.random() < 0.6 else tiles(canvas, rng)
    wall = plaster(canvas, rng)
    return {"floor": to_uint8(floor), "wall": to_uint8(wall)}
