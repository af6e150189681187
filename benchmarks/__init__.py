"""Benchmarks: each stage against a naive baseline measured in the same run (``python -m benchmarks``)."""
