"""Command lines of priormap: one module per tool with `main(argv=None) -> int`.

`tools/<tool>.py` and the console scripts of setup.py (`priormap-reconstruct`, ...) are thin
wrappers over these (the scene generator's is `scenes.cli`, as scenes may not import engine).
Every one prints a failure as one `error: ...` line on stderr and exits with status 2.

- `engine.cli.reconstruct`: `tools/reconstruct.py`, `priormap-reconstruct`
- `engine.cli.evaluate`: `tools/evaluate.py`, `priormap-evaluate`
- `engine.cli.build_library`: `tools/build_library.py`, `priormap-build-library`
- `engine.cli.benchmark`: `tools/benchmark.py`, `priormap-benchmark`
"""
