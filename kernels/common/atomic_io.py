"""Atomic file writes: a reader never sees a half-written output, a killed run never corrupts one.

Every file the project writes (run folders, evaluations, libraries, generated scenes) goes through
a temporary file beside the target, flushed to disk and renamed onto it in one step (`os.replace`).
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it is renamed onto `path` in one step.

    `suffix` defaults to the target's own suffix so that writers choosing a format by extension
    (trimesh, imageio, numpy) still see the right one.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix or target.suffix or ".tmp",
                                    dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any, *, sort_keys: bool = True) -> None:
    """Indented JSON with a final newline; `sort_keys=False` keeps the dict order (scene.json)."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=sort_keys) + "\n")


def write_with(path: str | os.PathLike, writer: Callable[[Path], None]) -> None:
    """Call `writer(tmp_path)` and move its result onto `path` atomically."""
    with atomic_path(path) as tmp:
        writer(tmp)
