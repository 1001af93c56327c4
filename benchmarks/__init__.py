"""Benchmarks: each compares against a reference measured in the same run and prints ratios (see README)."""
