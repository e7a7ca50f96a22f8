#!/usr/bin/env python3
"""Evaluate a reconstruction run against the ground truth (`priormap-evaluate`); `--help` lists every flag."""
from engine.cli.evaluate import main

if __name__ == "__main__":
    raise SystemExit(main())
