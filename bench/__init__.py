"""Benchmarks for `make bench`: one module `bench/bench_<section>.py` per section."""
