"""Benchmarks of the project's training, inference and data paths."""
