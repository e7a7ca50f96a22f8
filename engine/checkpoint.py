"""Checkpoints: one atomic .npz holding every array of the mapper state plus a JSON header."""
import io
import json
import os
from pathlib import Path

import numpy as np

from kernels.common.atomic_io import write_bytes

FORMAT_VERSION = 1
_HEADER = "__header__"


class CheckpointError(ValueError):
    """A checkpoint file is missing, truncated or of another format version."""


def flatten(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    """{'a': {'b': array}} -> {'a/b': array}; only arrays are kept."""
    flat = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, name + "/"))
        else:
            flat[name] = np.asarray(value)
    return flat


def unflatten(flat: dict[str, np.ndarray]) -> dict:
    tree: dict = {}
    for name, value in flat.items():
        node = tree
        *parents, leaf = name.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree


def save(path: str | os.PathLike, arrays: dict, header: dict) -> None:
    buffer = io.BytesIO()
    flat = flatten(arrays)
    flat[_HEADER] = np.frombuffer(json.dumps({"version": FORMAT_VERSION, **header}).encode(), np.uint8)
    np.savez(buffer, **flat)
    # the old checkpoint stays until the new one is complete, so its size is needed free on top
    write_bytes(path, buffer.getvalue(), what="the checkpoint (the previous one is kept until it is complete)")


def load(path: str | os.PathLike) -> tuple[dict, dict]:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no checkpoint")
    try:
        with np.load(path, allow_pickle=False) as data:
            flat = {name: data[name] for name in data.files}
    except Exception as error:  # noqa: BLE001 - numpy/zipfile raise OSError, ValueError, BadZipFile, EOFError...
        raise CheckpointError(f"{path}: unreadable checkpoint, truncated or corrupt ({type(error).__name__}: "
                              f"{error})") from None
    if _HEADER not in flat:
        raise CheckpointError(f"{path}: not a priormap checkpoint (no header)")
    header = _decode_header(path, flat.pop(_HEADER))
    if header.get("version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {header.get('version')}, expected {FORMAT_VERSION}")
    return unflatten(flat), header


def read_header(path: str | os.PathLike) -> dict:
    """The JSON header of a checkpoint, without reading its arrays (an .npz reads members on demand)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            raw = data[_HEADER] if _HEADER in data.files else None
    except Exception as error:  # noqa: BLE001 - as in load()
        raise CheckpointError(f"{path}: unreadable checkpoint, truncated or corrupt ({type(error).__name__}: "
                              f"{error})") from None
    if raw is None:
        raise CheckpointError(f"{path}: not a priormap checkpoint (no header)")
    return _decode_header(path, raw)


def _decode_header(path: Path, raw: np.ndarray) -> dict:
    try:
        header = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, ValueError) as error:
        raise CheckpointError(f"{path}: corrupt checkpoint header ({error})") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: corrupt checkpoint header (not a JSON object)")
    return header
