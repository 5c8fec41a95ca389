"""Command-line tools that measure the stack: benchmarks, profiles and diagnoses of the physics."""
