"""Pose text files -> validated float64 4x4 camera-to-world matrices."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from engine.datasets.errors import DatasetError
from kernels.common.camera import check_rigid


def read_text_file(path: Path, frame: int | None) -> str:
    """The text of a dataset file; DatasetError naming it (and the frame) when missing or unreadable."""
    if not path.is_file():
        raise DatasetError(path, frame, "file not found")
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise DatasetError(path, frame, f"cannot read ({type(error).__name__}: {error})") from error


def parse_numbers(path: Path, frame: int | None, text: str, where: str) -> list[float]:
    """The whitespace-separated numbers of `text` (`where`: the line, for the error message)."""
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


def _numeric_rows(path: Path, width: int, form: str, comments: bool):
    """(row, line number, numbers) of every non-empty line (and, with `comments`, not starting with
    '#') of a text file holding `width` numbers per line; `form` names the line format in errors."""
    row = 0
    for line_number, line in enumerate(read_text_file(path, None).splitlines(), start=1):
        text = line.strip()
        if not text or (comments and text.startswith("#")):
            continue
        numbers = parse_numbers(path, row, text, f"line {line_number}")
        if len(numbers) != width:
            raise DatasetError(path, row, f"line {line_number} has {len(numbers)} numbers, expected {width} ({form})")
        yield row, line_number, numbers
        row += 1


def read_trajectory(path: Path, validate: bool = True, comments: bool = False) -> np.ndarray:
    """A vMAP `traj_w_c.txt`: one row-major 4x4 T_wc per non-empty line -> [N, 4, 4] float64.

    Line i is frame i. With `validate`, every pose must be rigid (see `check_rigid`); with
    `comments`, lines starting with '#' are skipped (vMAP's own files have none).
    """
    poses = []
    for frame, _, numbers in _numeric_rows(path, 16, "one row-major 4x4 T_wc per line", comments):
        pose = np.array(numbers, dtype=np.float64).reshape(4, 4)
        poses.append(check_pose(path, frame, pose) if validate else pose)
    return np.array(poses, dtype=np.float64).reshape(-1, 4, 4)


def read_matrix(path: Path, frame: int | None, shapes: tuple[tuple[int, int], ...] = ((4, 4),)) -> np.ndarray:
    """A whitespace-separated matrix file (ScanNet pose/<i>.txt, intrinsic_*.txt) as float64.

    Non-finite values (ScanNet writes -inf for frames where tracking was lost) are returned as is.
    """
    text = read_text_file(path, frame)
    rows = [parse_numbers(path, frame, line, f"line {n + 1}")
            for n, line in enumerate(text.splitlines()) if line.strip()]
    row_lengths = {len(row) for row in rows}
    shape = (len(rows), row_lengths.pop() if len(row_lengths) == 1 else -1)
    if shape not in shapes:
        wanted = " or ".join(f"{r}x{c}" for r, c in shapes)
        raise DatasetError(path, frame, f"expected a {wanted} matrix, got rows of lengths {[len(r) for r in rows]}")
    return np.array(rows, dtype=np.float64)


UNIT_QUATERNION_TOLERANCE = 1e-3
"""Largest |‖q‖ - 1| accepted for a TUM pose quaternion (TUM writes 4 decimals: ~1e-4); the
quaternion is normalised after the check. A larger deviation is a scaled or corrupt row."""


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """A TUM RGB-D trajectory (groundtruth.txt): `timestamp tx ty tz qx qy qz qw` per line.

    Lines starting with '#' and blank lines are skipped. Returns (timestamps [N] seconds,
    T_wc [N, 4, 4] float64, 1-based line number of each row). Timestamps must increase strictly.
    Errors name the file and, as `frame`, the row's position among the pose rows.
    """
    from scipy.spatial.transform import Rotation

    timestamps, poses, lines = [], [], []
    for row, line_number, numbers in _numeric_rows(path, 8, "timestamp tx ty tz qx qy qz qw", comments=True):
        if not np.all(np.isfinite(numbers)):
            raise DatasetError(path, row, f"line {line_number}: non-finite value (NaN or inf)")
        timestamp, translation, quaternion = numbers[0], np.array(numbers[1:4]), np.array(numbers[4:8])
        norm = float(np.linalg.norm(quaternion))
        if abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE:
            raise DatasetError(path, row, f"line {line_number}: quaternion (qx qy qz qw) has norm {norm:.6f}, "
                                          f"not 1 (tolerance {UNIT_QUATERNION_TOLERANCE:g}): not a rotation")
        if timestamps and not timestamp > timestamps[-1]:
            raise DatasetError(path, row, f"line {line_number}: timestamp {timestamp!r} does not increase "
                                          f"(previous row: {timestamps[-1]!r})")
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_quat(quaternion / norm).as_matrix()  # scipy: scalar-last, as TUM
        pose[:3, 3] = translation
        timestamps.append(timestamp)
        poses.append(check_pose(path, row, pose))
        lines.append(line_number)
    return np.array(timestamps, np.float64), np.array(poses, np.float64).reshape(-1, 4, 4), lines
