"""The benchmark scripts and their harness, run from the repository root as
``python -m benchmarks.<name>`` (not installed with the library)."""
