#!/usr/bin/env python3
"""Generate a synthetic MuJoCo RGB-D scene (`priormap-generate`); `--help` lists every flag."""
from scenes.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
