"""Pose text files -> validated float64 4x4 camera-to-world matrices."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from engine.datasets.errors import DatasetError
from kernels.common.camera import check_rigid


def _read_text(path: Path, frame: int | None) -> str:
    if not path.is_file():
        raise DatasetError(path, frame, "file not found")
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise DatasetError(path, frame, f"cannot read ({type(error).__name__}: {error})") from error


def _parse_numbers(path: Path, frame: int | None, text: str, where: str) -> list[float]:
    try:
        return [float(token) for token in text.split()]
    except ValueError as error:
        raise DatasetError(path, frame, f"{where}: not a number ({error})") from error


def check_pose(path: Path, frame: int | None, T: np.ndarray) -> np.ndarray:
    """`check_rigid` with its ValueError turned into a DatasetError naming file and frame."""
    try:
        return check_rigid(T, "T_wc")
    except ValueError as error:
        raise DatasetError(path, frame, str(error)) from error


def read_trajectory(path: Path, validate: bool = True) -> np.ndarray:
    """A vMAP `traj_w_c.txt`: one row-major 4x4 T_wc per non-empty line -> [N, 4, 4] float64.

    Line i is frame i. With `validate`, every pose must be rigid (see `check_rigid`).
    """
    poses = []
    for line_number, line in enumerate(_read_text(path, None).splitlines()):
        if not line.strip():
            continue
        frame = len(poses)
        numbers = _parse_numbers(path, frame, line, f"line {line_number + 1}")
        if len(numbers) != 16:
            raise DatasetError(path, frame, f"line {line_number + 1} has {len(numbers)} numbers, expected 16 "
                                            "(one row-major 4x4 T_wc per line)")
        pose = np.array(numbers, dtype=np.float64).reshape(4, 4)
        poses.append(check_pose(path, frame, pose) if validate else pose)
    return np.array(poses, dtype=np.float64).reshape(-1, 4, 4)


def read_matrix(path: Path, frame: int | None, shapes: tuple[tuple[int, int], ...] = ((4, 4),)) -> np.ndarray:
    """A whitespace-separated matrix file (ScanNet pose/<i>.txt, intrinsic_*.txt) as float64.

    Non-finite values (ScanNet writes -inf for frames where tracking was lost) are returned as is.
    """
    text = _read_text(path, frame)
    rows = [_parse_numbers(path, frame, line, f"line {n + 1}")
            for n, line in enumerate(text.splitlines()) if line.strip()]
    row_lengths = {len(row) for row in rows}
    shape = (len(rows), row_lengths.pop() if len(row_lengths) == 1 else -1)
    if shape not in shapes:
        wanted = " or ".join(f"{r}x{c}" for r, c in shapes)
        raise DatasetError(path, frame, f"expected a {wanted} matrix, got rows of lengths {[len(r) for r in rows]}")
    return np.array(rows, dtype=np.float64)
