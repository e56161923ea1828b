"""SeqWM-JAX: Sequential World Models for multi-robot cooperation (ICLR 2026) in JAX/Flax."""

__version__ = "0.1.0"
