"""Retrieval descriptors of a masked object view, and retrieval of library entries by cosine similarity.

The paper embeds a crop of the object (background replaced by a fixed colour) with CLIP and
averages the embeddings of several rendered views per library entry. The default backend here
needs no downloaded weights: the same crop, resized to a fixed square, is described by

* colour: a soft-binned hue x saturation x value histogram of the object's pixels;
* gradients: unsigned gradient-orientation histograms (HOG-like) over the whole crop and a coarse
  grid of cells, silhouette edges against the fixed background included;
* shape: scale- and rotation-invariant mask statistics (distribution of pixel distances to the
  centroid over the RMS radius, eccentricity of the second moments, fill of the bounding box),

each block L2-normalised and weighted, then the whole vector L2-normalised. Cropping to the mask
box makes it invariant to the object's position and size in the frame, replacing the background
to whatever surrounds it. `ClipDescriptor` is the paper's backend (open_clip and a local weights
file, neither shipped).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from engine.config import DescriptorConfig
from engine.library.store import LibraryEntry, as_entries

DEFAULT_THRESHOLD = 0.85
"""Minimum cosine similarity of a retrieved entry (handcrafted backend), from
`engine.library.retrieval_study` on 48 generator objects (8 tabletop categories x 6; 8 ray-cast
views per entry, 3 query views each, closer and lower, over a random background): the same object
scores 0.73-0.996 (median 0.976, 5th percentile 0.90), other objects of its category median 0.37.
At 0.85 the true entry passes for 97.9 % of queries and 9.7 % of same-category others do, nearly
all of them the generator's look-alike cardboard boxes (box vs other box: median 0.90); those are
left to registration validation, the second filter. 0.90 would lose 5.6 % of true matches for
6.0 % false acceptances. The paper's 0.7 is for CLIP scores, which live on another scale."""


class DescriptorUnavailable(RuntimeError):
    """The requested descriptor backend cannot run here (missing package or weights)."""


def descriptor_kind(config: DescriptorConfig) -> str:
    """Identifier of a handcrafted configuration, stored with library entries."""
    digest = hashlib.sha256(json.dumps(dataclasses.asdict(config), sort_keys=True).encode()).hexdigest()[:10]
    return f"handcrafted-v1-{digest}"


# ---------------------------------------------------------------------------------------- crop


def _as_view(rgb, mask, min_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be [H, W, 3], got shape {rgb.shape}")
    if rgb.dtype == np.uint8:
        rgb = rgb.astype(np.float32) / 255.0
    elif not np.issubdtype(rgb.dtype, np.floating):
        raise ValueError(f"rgb must be uint8 or float in [0, 1], got dtype {rgb.dtype}")
    mask = np.asarray(mask)
    if mask.shape != rgb.shape[:2]:
        raise ValueError(f"mask has shape {mask.shape}, rgb has {rgb.shape[:2]}")
    mask = mask.astype(bool)
    if int(mask.sum()) < min_pixels:
        raise ValueError(f"mask has {int(mask.sum())} pixels, fewer than the {min_pixels} needed to describe an object")
    return np.clip(rgb.astype(np.float32), 0.0, 1.0), mask


def _resize(channel: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    # Pillow's bilinear filter widens its support when shrinking, so it averages (no aliasing).
    image = Image.fromarray(np.ascontiguousarray(channel, np.float32), mode="F")
    return np.asarray(image.resize((size, size), Image.BILINEAR), np.float32)


def crop_object(rgb, mask, config: DescriptorConfig = DescriptorConfig()) -> tuple[np.ndarray, np.ndarray]:
    """(rgb [S, S, 3], coverage [S, S] in [0, 1]) of the object: the mask's bounding square plus the
    margin, background replaced by `config.background`, resized to S = config.crop_size."""
    rgb, mask = _as_view(rgb, mask, config.min_mask_pixels)
    rows, columns = np.nonzero(mask)
    centre = np.array([rows.min() + rows.max(), columns.min() + columns.max()]) / 2.0
    side = int(np.ceil((max(np.ptp(rows), np.ptp(columns)) + 1) * (1 + 2 * config.crop_margin)))
    # floor(x + 0.5), not round(): half-even rounding would shift the crop by a pixel with the object.
    top, left = np.floor(centre - (side - 1) / 2.0 + 0.5).astype(int)
    canvas = np.empty((side, side, 3), np.float32)
    canvas[:] = config.background
    coverage = np.zeros((side, side), np.float32)
    src_rows = slice(max(top, 0), min(top + side, mask.shape[0]))
    src_cols = slice(max(left, 0), min(left + side, mask.shape[1]))
    dst_rows = slice(src_rows.start - top, src_rows.stop - top)
    dst_cols = slice(src_cols.start - left, src_cols.stop - left)
    inside = mask[src_rows, src_cols]
    canvas[dst_rows, dst_cols][inside] = rgb[src_rows, src_cols][inside]
    coverage[dst_rows, dst_cols] = inside
    resized = np.stack([_resize(canvas[..., c], config.crop_size) for c in range(3)], axis=-1)
    return np.clip(resized, 0.0, 1.0), np.clip(_resize(coverage, config.crop_size), 0.0, 1.0)


# ---------------------------------------------------------------------------------------- blocks


def _unit(vector: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    return vector / norm if norm > 0 else vector


def _soft_bins(values: np.ndarray, bins: int, low: float, high: float, circular: bool = False):
    """(lower bin index, upper bin index, weight of the upper one) of linear interpolation between bin centres."""
    position = (values - low) / (high - low) * bins - 0.5
    lower = np.floor(position)
    weight = position - lower
    lower = lower.astype(np.int64)
    upper = lower + 1
    if circular:
        return lower % bins, upper % bins, weight
    weight = np.where(lower < 0, 1.0, np.where(upper > bins - 1, 0.0, weight))
    return np.clip(lower, 0, bins - 1), np.clip(upper, 0, bins - 1), weight


def _hsv(rgb: np.ndarray) -> np.ndarray:
    """[..., 3] hue in [0, 1), saturation, value of RGB in [0, 1]."""
    maximum, minimum = rgb.max(axis=-1), rgb.min(axis=-1)
    chroma = maximum - minimum
    safe = np.where(chroma > 1e-8, chroma, 1.0)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    hue = np.where(maximum == r, ((g - b) / safe) % 6.0,
                   np.where(maximum == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0)) / 6.0
    hue = np.where(chroma > 1e-8, hue, 0.0)
    saturation = np.where(maximum > 1e-8, chroma / np.where(maximum > 1e-8, maximum, 1.0), 0.0)
    return np.stack([hue % 1.0, saturation, maximum], axis=-1)


def colour_histogram(rgb: np.ndarray, weights: np.ndarray, config: DescriptorConfig) -> np.ndarray:
    """Soft hue x saturation x value histogram of pixels weighted by mask coverage, L2-normalised."""
    chosen = weights > 0.5
    hsv = _hsv(rgb[chosen].astype(np.float64))
    weight = weights[chosen].astype(np.float64)
    shape = (config.hue_bins, config.saturation_bins, config.value_bins)
    hue = _soft_bins(hsv[:, 0], shape[0], 0.0, 1.0, circular=True)
    sat = _soft_bins(hsv[:, 1], shape[1], 0.0, 1.0)
    val = _soft_bins(hsv[:, 2], shape[2], 0.0, 1.0)
    histogram = np.zeros(shape)
    for h_index, h_weight in ((hue[0], 1 - hue[2]), (hue[1], hue[2])):
        for s_index, s_weight in ((sat[0], 1 - sat[2]), (sat[1], sat[2])):
            for v_index, v_weight in ((val[0], 1 - val[2]), (val[1], val[2])):
                np.add.at(histogram, (h_index, s_index, v_index), weight * h_weight * s_weight * v_weight)
    return _unit(histogram.ravel())


def gradient_histograms(rgb: np.ndarray, coverage: np.ndarray, config: DescriptorConfig) -> np.ndarray:
    """Magnitude-weighted soft orientation histograms: whole crop, then each grid cell; L2-normalised."""
    grey = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    gy, gx = np.gradient(grey)
    magnitude = np.hypot(gx, gy)
    angle = np.arctan2(gy, gx) % np.pi
    lower, upper, weight = _soft_bins(angle, config.orientation_bins, 0.0, np.pi, circular=True)
    size = grey.shape[0]
    cell = np.minimum((np.arange(size) * config.gradient_grid) // size, config.gradient_grid - 1)
    cell_index = cell[:, None] * config.gradient_grid + cell[None, :]
    cells = np.zeros((config.gradient_grid**2, config.orientation_bins))
    np.add.at(cells, (cell_index, lower), magnitude * (1 - weight))
    np.add.at(cells, (cell_index, upper), magnitude * weight)
    blocks = [cells.sum(axis=0)] + list(cells)
    return _unit(np.concatenate([_unit(block) for block in blocks]))


def shape_statistics(coverage: np.ndarray, config: DescriptorConfig) -> np.ndarray:
    """Soft histograms of centroid distance / RMS radius, eccentricity and bounding-box fill; L2-normalised."""
    rows, columns = np.nonzero(coverage > 0.5)
    points = np.stack([rows, columns], axis=1).astype(np.float64)
    centred = points - points.mean(axis=0)
    radius = np.linalg.norm(centred, axis=1)
    rms = max(float(np.sqrt(np.mean(radius**2))), 1e-9)
    radial = np.zeros(config.radial_bins)
    lower, upper, weight = _soft_bins(np.minimum(radius / rms, 2.0 - 1e-9), config.radial_bins, 0.0, 2.0)
    np.add.at(radial, lower, 1 - weight)
    np.add.at(radial, upper, weight)
    eigen = np.linalg.eigvalsh(np.cov(centred.T) + 1e-9 * np.eye(2))
    eccentricity = np.sqrt(max(0.0, 1.0 - eigen[0] / eigen[1]))
    extent = (np.ptp(rows) + 1) * (np.ptp(columns) + 1)
    fill = len(points) / extent
    scalars = []
    for value in (eccentricity, fill):
        histogram = np.zeros(4)
        low, high, w = _soft_bins(np.array([value]), 4, 0.0, 1.0)
        histogram[low] += 1 - w
        histogram[high] += w
        scalars.append(histogram)
    return _unit(np.concatenate([_unit(radial), *scalars]))


# ---------------------------------------------------------------------------------------- backends


class HandcraftedDescriptor:
    """Colour + gradient + shape descriptor of a masked view; offline, deterministic."""

    def __init__(self, config: DescriptorConfig = DescriptorConfig()):
        self.config = config
        self.kind = descriptor_kind(config)

    def describe(self, rgb, mask) -> np.ndarray:
        """[D] float64 unit descriptor of the object under `mask` (bool [H, W]) in `rgb` ([H, W, 3])."""
        config = self.config
        crop, coverage = crop_object(rgb, mask, config)
        blocks = (config.colour_weight * colour_histogram(crop, coverage, config),
                  config.gradient_weight * gradient_histograms(crop, coverage, config),
                  config.shape_weight * shape_statistics(coverage, config))
        return _unit(np.concatenate(blocks))

    def describe_views(self, rgbs: Iterable, masks: Iterable) -> np.ndarray:
        """Unit mean of the descriptors of several views of one object (a library entry's vector)."""
        return average_descriptors([self.describe(rgb, mask) for rgb, mask in zip(rgbs, masks, strict=True)])


class ClipDescriptor:
    """The paper's backend: an open_clip image embedding of the background-replaced crop.

    open_clip (pip install open_clip_torch) and a local weights file are needed; neither is a
    priormap dependency, and nothing is downloaded.
    """

    def __init__(self, weights_path: str | os.PathLike, model_name: str = "ViT-bigG-14", device: str = "cpu",
                 crop: DescriptorConfig = DescriptorConfig(crop_size=224, background=(1.0, 1.0, 1.0))):
        try:
            import open_clip
        except ImportError:
            raise DescriptorUnavailable(
                "the CLIP descriptor needs the open_clip package (pip install open_clip_torch) and a local "
                "weights file; it is not installed here. Use the 'handcrafted' descriptor instead.") from None
        weights = Path(weights_path)
        if not weights.is_file():
            raise DescriptorUnavailable(f"CLIP weights file {weights} not found (model {model_name}); "
                                        "download it once and pass its path, or use the 'handcrafted' descriptor")
        self.crop = crop
        self.device = device
        self.kind = f"clip-{model_name}-{weights.name}"
        self._model, _, self._preprocess = open_clip.create_model_and_transforms(model_name, pretrained=str(weights),
                                                                                 device=device)
        self._model.eval()

    def describe(self, rgb, mask) -> np.ndarray:
        import torch
        from PIL import Image

        crop, _ = crop_object(rgb, mask, self.crop)
        image = self._preprocess(Image.fromarray((crop * 255 + 0.5).astype(np.uint8)))[None].to(self.device)
        with torch.no_grad():
            embedding = self._model.encode_image(image)[0].float().cpu().numpy().astype(np.float64)
        return _unit(embedding)

    def describe_views(self, rgbs: Iterable, masks: Iterable) -> np.ndarray:
        return average_descriptors([self.describe(rgb, mask) for rgb, mask in zip(rgbs, masks, strict=True)])


def make_descriptor(backend: str = "handcrafted", *, weights_path: str | os.PathLike | None = None,
                    model_name: str = "ViT-bigG-14", device: str = "cpu",
                    config: DescriptorConfig = DescriptorConfig()):
    """A descriptor backend by name: 'handcrafted' (default, offline) or 'clip' (needs weights_path)."""
    if backend == "handcrafted":
        return HandcraftedDescriptor(config)
    if backend == "clip":
        if weights_path is None:
            raise DescriptorUnavailable("the 'clip' descriptor needs weights_path (a local open_clip weights file)")
        return ClipDescriptor(weights_path, model_name=model_name, device=device)
    raise ValueError(f"unknown descriptor backend {backend!r}; choose 'handcrafted' or 'clip'")


# ---------------------------------------------------------------------------------------- retrieval


def average_descriptors(descriptors: Sequence[np.ndarray]) -> np.ndarray:
    """Unit-length mean of unit descriptors (the paper averages the CLIP embeddings of views)."""
    stacked = np.asarray([np.asarray(d, np.float64) for d in descriptors])
    if stacked.ndim != 2 or len(stacked) == 0:
        raise ValueError(f"average_descriptors: need a non-empty list of equal-length vectors, got {stacked.shape}")
    mean = stacked.mean(axis=0)
    if not np.any(mean):
        raise ValueError("average_descriptors: the mean descriptor is zero")
    return _unit(mean)


def cosine_similarity(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"cosine_similarity: descriptors must be 1-D of equal length, got {a.shape} and {b.shape}")
    denominator = float(np.linalg.norm(a) * np.linalg.norm(b))
    if denominator == 0:
        raise ValueError("cosine_similarity: zero descriptor")
    return float(a @ b / denominator)


def retrieve(query: np.ndarray, library, category: str | None, top_k: int = 3, threshold: float = DEFAULT_THRESHOLD,
             kind: str | None = None) -> list[tuple[LibraryEntry, float]]:
    """Up to `top_k` (entry, cosine similarity) of `category` scoring >= `threshold`, best first.

    category None (a dataset without classes): entries of every category compete.
    library: a `Library` (corrupt entries skipped with a warning) or any iterable of entries.
    kind: the query's descriptor kind; entries of another kind (or length) are skipped with a warning.
    Ties are broken by entry name, so the order is deterministic.
    """
    if top_k < 1:
        raise ValueError(f"top_k must be >= 1, got {top_k}")
    query = np.asarray(query, np.float64)
    scored, skipped = [], []
    for entry in as_entries(library):
        if category is not None and entry.category != category:
            continue
        if (kind is not None and entry.descriptor_kind != kind) or entry.descriptor.shape != query.shape:
            skipped.append(entry.name)
            continue
        score = cosine_similarity(query, entry.descriptor)
        if score >= threshold:
            scored.append((entry, score))
    if skipped:
        warnings.warn(f"retrieve: skipped entries with another descriptor kind or length than the query "
                      f"({kind}, {query.shape[0]}): {skipped}", stacklevel=2)
    scored.sort(key=lambda item: (-item[1], item[0].name))
    return scored[:top_k]
