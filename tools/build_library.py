#!/usr/bin/env python3
"""Build an object library from meshes or a run (`priormap-build-library`); `--help` lists every flag."""
from engine.cli.build_library import main

if __name__ == "__main__":
    raise SystemExit(main())
