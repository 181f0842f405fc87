"""Test tiers: ``pytest -m "not slow"`` is the development loop (minutes on two cores); plain
``pytest`` runs everything (what CI runs).

``slow`` marks the tests that start processes (train.py, eval.py, scripts, Ray, worker pools), train
for more than a few updates, or run long episodes on big maps. Every component keeps fast unit
tests outside the marker.
"""

from __future__ import annotations


def pytest_configure(config) -> None:
    config.addinivalue_line(
        "markers",
        "slow: subprocess runs of train.py / eval.py / scripts, training runs, Ray, worker pools, long "
        "episodes on big maps and benchmark smoke runs; deselect with -m \"not slow\"",
    )
