"""Benchmarks behind `tools/benchmark.py <name>`: one module per subcommand with `main(argv)`."""
