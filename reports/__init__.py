"""Experiment reports from semmap's runs, benchmarks and evaluations (planned)."""

__all__: list[str] = []
