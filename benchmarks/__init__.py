"""Benchmarks, each run from the repository root as `python3 -m benchmarks.NAME` (`--help`);
results in benchmarks/results/. Module names shadow none of the packages they measure."""
