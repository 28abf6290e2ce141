"""Benchmarks: each bench_*.py prints measured numbers against a baseline measured in the same run."""
