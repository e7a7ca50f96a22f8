#!/usr/bin/env python3
"""Reconstruct a sequence object by object (`priormap-reconstruct`); `--help` lists every flag."""
from engine.cli.reconstruct import main

if __name__ == "__main__":
    raise SystemExit(main())
