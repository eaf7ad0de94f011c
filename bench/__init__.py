"""Benchmarks: each runs the project and a baseline in one process and reports the ratio."""
