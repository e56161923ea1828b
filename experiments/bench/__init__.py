"""Benchmarks: each script prints a table and writes JSON (SPEC section 5)."""
