"""`python -m engine.library.cli list|show|verify ROOT [NAME]`: inspect an object library.

list    one table row per entry (corrupt entries are listed with their problem)
show    every stored field of one entry (NAME required)
verify  re-read every entry and its checksums; exit status 1 if any is corrupt
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
from rich.console import Console
from rich.table import Table

from engine.library.store import Library, LibraryEntry, LibraryError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m engine.library.cli", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=("list", "show", "verify"), help="what to do")
    parser.add_argument("root", help="library directory (one sub-directory per entry)")
    parser.add_argument("name", nargs="?", help="entry name (show only)")
    return parser


def _row(entry: LibraryEntry) -> list[str]:
    return [entry.name, entry.category, f"{entry.provenance.source}: {entry.provenance.describe()}",
            str(len(entry.points)), str(len(entry.keyframe_poses)), str(entry.descriptor.size)]


def _print_table(rows: list[list[str]], problems: list[tuple[str, str]]) -> None:
    table = Table(title="object library")
    for column in ("name", "category", "provenance", "points", "views", "descriptor dim"):
        table.add_column(column)
    for row in rows:
        table.add_row(*row)
    for name, problem in problems:
        table.add_row(name, "[red]CORRUPT[/red]", problem, "-", "-", "-")
    Console(width=160).print(table)


def _show(entry: LibraryEntry) -> None:
    extent = entry.extent
    lines = [
        f"name            {entry.name}",
        f"category        {entry.category}",
        f"provenance      {entry.provenance.source}: {entry.provenance.describe()} "
        f"(created {entry.provenance.created_utc}, priormap {entry.provenance.priormap_version})",
        f"box extent      {extent[0]:.4f} x {extent[1]:.4f} x {extent[2]:.4f} m",
        f"model           resolutions {list(entry.model.spec.resolutions)}, geometry MLP "
        f"{list(entry.model.spec.geometry_widths)}, colour MLP {list(entry.model.spec.color_widths)}, "
        f"dtype {entry.model.grid_shape.dtype}",
        f"cloud           {len(entry.points)} points, voxel {entry.voxel_size * 1000:.2f} mm, FPFH {entry.fpfh.shape}",
        f"keyframes       {len(entry.keyframe_poses)}",
        f"descriptor      {entry.descriptor.size} values, kind {entry.descriptor_kind}",
        f"object_to_cube  {np.array2string(entry.model.object_to_cube, precision=4)}",
    ]
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        library = Library(args.root, create=False)
        if args.command == "show":
            if not args.name:
                print("show needs an entry NAME", file=sys.stderr)
                return 2
            _show(library.get(args.name))
            return 0
        problems = library.verify()
        if args.command == "verify":
            for name, problem in problems:
                print(f"CORRUPT {name}: {problem}")
            print(f"{len(library.names()) - len(problems)} of {len(library.names())} entries OK")
            return 1 if problems else 0
        broken = {name for name, _ in problems}
        _print_table([_row(library.get(name)) for name in library.names() if name not in broken], problems)
        return 0
    except LibraryError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
