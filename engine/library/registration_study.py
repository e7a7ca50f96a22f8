"""How well a library retrieves and registers the objects of a video, frame by frame, without mapping.

    python -m engine.library.registration_study LIBRARY SEQUENCE [--every 6] [--add-s-cm 1] [--json OUT]

Every `--every`-th frame, each ground-truth object whose mask has at least `--min-pixels` pixels is
matched as the mapper would on its first sight (`AutoMatcher`: descriptor retrieval, FPFH + RANSAC +
ICP, reprojection check) and judged against the sequence's ground truth (`GroundTruthMatcher`): is
the pose validated, is the entry the object's own, and how far is the pose (rotation, centre,
ADD-S). The mapper attempts an object a few times at most (`priors.max_attempts`); this study says
how often a single attempt succeeds, per object and in all.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import warnings

import numpy as np

from engine.config import load_config
from engine.datasets import DatasetError, open_sequence
from engine.library.matching import AutoMatcher, GroundTruthMatcher, ObjectObservation, judge_match
from engine.library.store import Library, LibraryError
from kernels.common.atomic_io import write_json


@dataclasses.dataclass
class StudyAttempt:
    """One automatic match of one object in one frame, and its verdict."""

    instance_id: int
    name: str
    frame_index: int
    pixels: int
    validated: bool
    right_entry: bool
    entry_name: str | None
    similarity: float
    fitness: float
    in_mask: float
    not_in_front: float
    rotation_deg: float
    centre_m: float
    add_s_m: float
    seconds: float
    reason: str


def registration_study(entries, sequence, prior_config, frame_stride: int = 6, min_pixels: int = 100,
                       registration_config=None, on_attempt=None) -> list[StudyAttempt]:
    """StudyAttempts of every ground-truth object with a library entry, every `frame_stride`-th frame
    of `sequence` (an engine.datasets Sequence with scene.json objects)."""
    if frame_stride < 1 or min_pixels < 1:
        raise ValueError(f"registration_study: frame_stride and min_pixels must be >= 1, got {frame_stride}, "
                         f"{min_pixels}")
    matcher = AutoMatcher(entries, prior_config, registration_config)
    truth = GroundTruthMatcher(entries, sequence.objects)
    by_name = {entry.name: entry for entry in entries}
    expected = {info.instance_id: truth.expected(info.instance_id) for info in sequence.objects}
    studied = [info for info in sequence.objects if expected[info.instance_id] is not None]
    attempts = []
    for position in range(0, len(sequence), frame_stride):
        frame = sequence[position]
        for info in studied:
            mask = frame.instance == info.instance_id
            if np.count_nonzero(mask) < min_pixels:
                continue
            observation = ObjectObservation(info.instance_id, frame.index, np.asarray(frame.rgb, np.float32),
                                            frame.depth, mask, frame.T_wc, frame.intrinsics, info.category)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                match = matcher.match(observation)
            right, error = judge_match(match.entry_name if match.success else None, match.T_world_entry,
                                       expected[info.instance_id], by_name)
            error = error or {"rotation_deg": float("nan"), "centre_m": float("nan"), "add_s_m": float("nan")}
            attempt = StudyAttempt(info.instance_id, info.name, int(frame.index), int(np.count_nonzero(mask)),
                                   match.success, right, match.entry_name, match.similarity, match.fitness,
                                   match.in_mask, match.not_in_front, error["rotation_deg"], error["centre_m"],
                                   error["add_s_m"], match.seconds, match.reason)
            attempts.append(attempt)
            if on_attempt is not None:
                on_attempt(attempt)
    return attempts


def summarise(attempts: list[StudyAttempt], add_s_m: float = 0.01) -> dict:
    """Per object and overall: attempts, % validated, % with the right entry, % right entry with
    ADD-S < add_s_m, and the median ADD-S of the right-entry poses."""
    def block(rows):
        right = [a for a in rows if a.validated and a.right_entry]
        percent = (lambda n: 100.0 * n / len(rows) if rows else float("nan"))
        return {"attempts": len(rows), "validated_pct": percent(sum(a.validated for a in rows)),
                "right_entry_pct": percent(len(right)),
                "right_pose_pct": percent(sum(a.add_s_m < add_s_m for a in right)),
                "median_add_s_mm": float(np.median([a.add_s_m for a in right]) * 1e3) if right else float("nan")}
    names = {a.instance_id: a.name for a in attempts}
    return {"add_s_m": add_s_m, "objects": {names[i]: block([a for a in attempts if a.instance_id == i])
                                            for i in sorted(names)},
            "all": block(attempts)}


def format_summary(summary: dict) -> str:
    lines = ["| object | attempts | validated % | right entry % | right entry + ADD-S < "
             f"{summary['add_s_m'] * 100:g} cm % | median ADD-S mm |", "|---|---|---|---|---|---|"]
    for name, row in [*summary["objects"].items(), ("all", summary["all"])]:
        lines.append(f"| {name} | {row['attempts']} | {row['validated_pct']:.1f} | {row['right_entry_pct']:.1f} | "
                     f"{row['right_pose_pct']:.1f} | {row['median_add_s_mm']:.1f} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m engine.library.registration_study",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("library", help="library folder")
    parser.add_argument("sequence", help="sequence folder with scene.json ground truth (e.g. data/tabletop/seq1)")
    parser.add_argument("--every", type=int, default=6, help="study every N-th frame (count; default 6)")
    parser.add_argument("--min-pixels", type=int, default=100,
                        help="skip masks smaller than this (pixels; default 100, the mapper's creation threshold)")
    parser.add_argument("--add-s-cm", type=float, default=1.0,
                        help="a right-entry pose counts as right below this ADD-S (centimetres; default 1)")
    parser.add_argument("--json", default=None, help="also write every attempt and the summary to this JSON file")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        entries = Library(args.library, create=False).load_all()
        sequence = open_sequence(args.sequence)
    except (LibraryError, DatasetError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    if not sequence.objects:
        print(f"error: {args.sequence}: no scene.json objects, so no ground truth to judge against", file=sys.stderr)
        return 1

    def report(a: StudyAttempt) -> None:
        verdict = ("right" if a.right_entry else "WRONG ENTRY") if a.validated else f"failed: {a.reason}"
        pose = f", ADD-S {a.add_s_m * 1e3:.1f} mm, centre {a.centre_m * 1e2:.2f} cm" if a.validated else ""
        print(f"frame {a.frame_index:4d} {a.name}: {verdict}{pose} ({a.seconds:.1f} s)", file=sys.stderr)

    attempts = registration_study(entries, sequence, load_config().priors, args.every, args.min_pixels,
                                  on_attempt=report)
    summary = summarise(attempts, args.add_s_cm / 100.0)
    print(format_summary(summary))
    if args.json:
        write_json(args.json, {"attempts": [dataclasses.asdict(a) for a in attempts], "summary": summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())
