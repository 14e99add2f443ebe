"""Benchmarks (``insar-metrology bench``): ratios against a baseline measured in the same run."""
