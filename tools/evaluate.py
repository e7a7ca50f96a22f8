#!/usr/bin/env python3
"""Evaluate a reconstruction run: `python tools/evaluate.py runs/tabletop --gt data/tabletop [--help]`."""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from engine.evaluation.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
