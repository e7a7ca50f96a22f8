"""Atomic file writes: a reader never sees a half-written output, a killed run never corrupts one.

Every file the project writes (run folders, evaluations, libraries, generated scenes) goes through
a temporary file beside the target, flushed to disk and renamed onto it in one step (`os.replace`).
Temporary files are hidden and named `.partial-<target name>.*`, so the next writer of a folder
can remove what a killed one left (`remove_partial_files`). Outputs get the permissions the
umask asks for (mkstemp alone would make every file 0600). Before writing bytes, the free space is
checked: a full disk is a one-line `InsufficientSpace` naming the file, not a truncated write.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator

PARTIAL_PREFIX = ".partial-"
"""Name prefix of every temporary file and folder (hidden; removed by the folder's next writer)."""


class InsufficientSpace(OSError):
    """Not enough free space for a file about to be written (errno ENOSPC; the message names it)."""


def current_umask() -> int:
    """The process umask, read without changing it where /proc says it (os.umask would, briefly)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Permissions of a new file under the current umask (what `open` would give)."""
    return 0o666 & ~current_umask()


def folder_mode() -> int:
    """Permissions of a new folder under the current umask (what `mkdir` would give)."""
    return 0o777 & ~current_umask()


def remove_partial_files(folder: str | os.PathLike, recursive: bool = True) -> list[Path]:
    """Remove the temporary files and folders that killed writers left in `folder` (and below);
    call it only while holding the folder's lock, as a live writer's temporaries look the same."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    pattern = f"**/{PARTIAL_PREFIX}*" if recursive else f"{PARTIAL_PREFIX}*"
    removed = []
    for path in sorted(folder.glob(pattern), key=lambda p: len(p.parts), reverse=True):
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        removed.append(path)
    return removed


def check_free_space(path: str | os.PathLike, size_bytes: int, what: str = "") -> None:
    """InsufficientSpace unless the file system of `path`'s folder has `size_bytes` free."""
    target = Path(path)
    folder = target.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return  # cannot tell: let the write itself report
    if free < size_bytes:
        raise InsufficientSpace(errno.ENOSPC, f"not enough free space to write {what or 'it'}: needs "
                                f"{_mib(size_bytes)}, {_mib(free)} free on that file system", str(target))


def _mib(size_bytes: int) -> str:
    return f"{size_bytes / 2**20:.1f} MiB"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it is renamed onto `path` in one step.

    `suffix` defaults to the target's own suffix so that writers choosing a format by extension
    (trimesh, imageio, numpy) still see the right one.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f"{PARTIAL_PREFIX}{target.name}.",
                                    suffix=suffix or target.suffix or ".tmp", dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.chmod(tmp, file_mode())
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(path: str | os.PathLike, data: bytes, what: str = "") -> None:
    """Write `data` atomically. Until the rename, the old file and the new one both exist, so the
    free space needed is the new file's size (checked first: InsufficientSpace names the file)."""
    check_free_space(path, len(data), what or Path(path).name)
    try:
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
    except OSError as error:
        if error.filename is not None and Path(error.filename).name == Path(path).name:
            raise
        # name the target, not the hidden temporary (a full disk fails mid-write with no name at all)
        raise OSError(error.errno, error.strerror or str(error), str(path)) from error


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any, *, sort_keys: bool = True) -> None:
    """Indented JSON with a final newline; `sort_keys=False` keeps the dict order (scene.json)."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=sort_keys) + "\n")


def write_with(path: str | os.PathLike, writer: Callable[[Path], None]) -> None:
    """Call `writer(tmp_path)` and move its result onto `path` atomically."""
    with atomic_path(path) as tmp:
        writer(tmp)
