"""Point encodings of the neural-field kernels, by `ModelSpec.encoding` (interface: `base`)."""
import functools

from kernels.spec import ModelSpec
from kernels.taichi.field.encodings.base import BlockEncoding, Encoding
from kernels.taichi.field.encodings.frequency import FrequencyEncoding
from kernels.taichi.field.encodings.grid import GridEncoding

ENCODINGS = {cls.name: cls for cls in (GridEncoding, FrequencyEncoding)}
"""Encoding classes by name; kernels/spec.py lists the same names (ENCODINGS) with their sizes."""

__all__ = ["ENCODINGS", "BlockEncoding", "Encoding", "build_encoding"]


@functools.lru_cache(maxsize=None)
def build_encoding(spec: ModelSpec, dt) -> Encoding:
    """The encoding of `spec` for float type `dt` (its ti.funcs built once per pair)."""
    if spec.encoding not in ENCODINGS:
        raise ValueError(f"no Taichi kernels for encoding {spec.encoding!r}; known: {sorted(ENCODINGS)}")
    return ENCODINGS[spec.encoding](spec, dt)
