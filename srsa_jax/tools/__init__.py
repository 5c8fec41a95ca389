"""Benchmark and sweep tools run as `python -m srsa_jax.tools.<name>`."""
