#!/usr/bin/env python3
"""Run a benchmark batch of (scene, method) tasks, serially or on Ray (`priormap-run-batch`); `--help` lists every flag."""
from engine.benchmarks.batch import main

if __name__ == "__main__":
    raise SystemExit(main())
