#!/usr/bin/env python3
"""Run a benchmark batch: `python tools/run_batch.py MANIFEST.json [--workers N | --ray-address ADDR]`.

Every (scene, method) pair of the manifest is one task (generate the scene if needed, reconstruct,
evaluate) run serially, on a local Ray instance (--workers N) or on a Ray cluster (--ray-address);
the table of all of them goes to <out>/batch.json and <out>/batch.md. Manifest format and fault
tolerance: engine/benchmarks/batch.py; README "Running at scale".
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

if __name__ == "__main__":
    from engine.benchmarks.batch import main

    sys.exit(main())
