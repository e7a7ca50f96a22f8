"""Benchmarks: `priormap-benchmark <name> [--help]` (`tools/benchmark.py`); one module of
`engine.benchmarks` per name, each with `main(argv)`."""
from __future__ import annotations

import importlib
import sys

from kernels.common.errors import BackendUnavailable

SUBCOMMANDS = ("kernels", "warp", "scenes", "mapper", "quality", "growth_ablation", "priors", "background")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SUBCOMMANDS:
        print(__doc__)
        print("subcommands:", ", ".join(SUBCOMMANDS))
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    # imported by name: each benchmark pulls in what it measures (the generator, the mapper, ...)
    module = importlib.import_module(f"engine.benchmarks.{argv[0]}")
    try:
        return int(module.main(argv[1:]) or 0)
    except BackendUnavailable as error:  # --backend gpu without CUDA, from whichever benchmark
        print(f"error: {error}", file=sys.stderr)
        return 2
