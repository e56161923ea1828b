"""SeqWM-JAX experiments: named configs, benchmarks, baselines and result tables."""
