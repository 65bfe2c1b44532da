"""Benchmarks: figures with their baselines measured in the same run (``python -m benchmarks.<name>``
from the repository root; each module's docstring gives its commands)."""
