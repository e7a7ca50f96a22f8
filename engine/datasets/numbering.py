"""Numbered frame files (`rgb_<i>.png`, `<i>.jpg`): discovery, gap and count checks."""
from __future__ import annotations

import re
from pathlib import Path

from engine.datasets.errors import DatasetError


def numbered_files(folder: Path, prefix: str, suffix: str, *, only_frames: bool = False) -> dict[int, Path]:
    """Frame number -> file for every `<prefix><number><suffix>` in `folder`.

    Numbers are written without zero padding (how vMAP and SensReader name them); a padded name
    is an error because those tools would not find it. Hidden files are ignored; with
    `only_frames`, any other file is an error (vMAP counts every file in depth/ as a frame).
    """
    if not folder.is_dir():
        raise DatasetError(folder, None, f"folder not found (expected {prefix}<i>{suffix} files in it)")
    pattern = re.compile(rf"^{re.escape(prefix)}([0-9]+){re.escape(suffix)}$")
    files: dict[int, Path] = {}
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):
            continue
        match = pattern.match(entry.name)
        if match is None:
            if only_frames:
                raise DatasetError(entry, None, f"unexpected file in {folder.name}/: only {prefix}<i>{suffix} "
                                                "frames may be there (vMAP counts every file as a frame)")
            continue
        number = int(match.group(1))
        if match.group(1) != str(number):
            raise DatasetError(entry, number, f"zero-padded frame number; name it {prefix}{number}{suffix}")
        files[number] = entry
    if not files:
        raise DatasetError(folder, None, f"no frames found (expected {prefix}<i>{suffix} files)")
    return files


def check_contiguous(files: dict[int, Path], folder: Path, prefix: str, suffix: str) -> list[int]:
    """Frame numbers must be exactly 0..N-1; returns them sorted."""
    numbers = sorted(files)
    for expected, number in enumerate(numbers):
        if number != expected:
            raise DatasetError(folder / f"{prefix}{expected}{suffix}", expected,
                               f"missing frame {expected}: {prefix}{expected}{suffix} not found in {folder.name}/ "
                               f"although frames up to {numbers[-1]} exist (frames must be numbered 0..N-1)")
    return numbers


def check_strided(files: dict[int, Path], folder: Path, prefix: str, suffix: str) -> list[int]:
    """Frame numbers must be start, start+s, start+2s, ... (SensReader's frame_skip); returns them sorted."""
    numbers = sorted(files)
    if len(numbers) < 2:
        return numbers
    step = numbers[1] - numbers[0]
    for previous, number in zip(numbers, numbers[1:]):
        if number - previous != step:
            missing = previous + step if number - previous > step else number
            raise DatasetError(folder / f"{prefix}{missing}{suffix}", missing,
                               f"frame numbering breaks at frame {missing} in {folder.name}/: frames go "
                               f"{numbers[0]}, {numbers[0] + step}, ... in steps of {step} but "
                               f"{previous} is followed by {number}")
    return numbers


def check_same_frames(sources: dict[str, list[int]], root: Path) -> list[int]:
    """Every source (folder or pose file) must list the same frames; returns them sorted."""
    frame_sets = {name: set(frames) for name, frames in sources.items()}
    all_frames = sorted(set().union(*frame_sets.values()))
    for frame in all_frames:
        lacking = [name for name, frames in frame_sets.items() if frame not in frames]
        if lacking:
            counts = ", ".join(f"{name}: {len(frames)}" for name, frames in sources.items())
            raise DatasetError(root, frame, f"frame counts differ ({counts}); frame {frame} is missing "
                                            f"from {', '.join(lacking)}")
    return all_frames
