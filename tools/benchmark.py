#!/usr/bin/env python3
"""Benchmarks (`priormap-benchmark`): `python tools/benchmark.py <name> --help`; no name lists them."""
from engine.cli.benchmark import main

if __name__ == "__main__":
    raise SystemExit(main())
