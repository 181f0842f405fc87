"""Aggregates of docs/spec.md#metrics: mean, std and count; null-able metrics count defined episodes."""

import math

import pytest

from permqn.evaluation.metrics import aggregate, combine


def test_aggregate_mean_std_count_and_nulls():
    eps = [{"coverage": 1.0, "t99": 10.0}, {"coverage": 0.5, "t99": None}, {"coverage": 0.9, "t99": 20.0}]
    a = aggregate(eps)
    assert a["coverage"] == pytest.approx(0.8) and a["coverage_count"] == 3
    assert a["coverage_std"] == pytest.approx(math.sqrt(((0.2) ** 2 + 0.3 ** 2 + 0.1 ** 2) / 3))
    assert a["t99"] == pytest.approx(15.0) and a["t99_count"] == 2 and a["t99_std"] == pytest.approx(5.0)
    none = aggregate([{"t99": None}])
    assert none["t99"] is None and none["t99_std"] is None and none["t99_count"] == 0


def test_combine_over_maps_pools_episodes():
    map_a = [{"coverage": 1.0, "t99": 4.0}, {"coverage": 0.8, "t99": 6.0}]
    map_b = [{"coverage": 0.4, "t99": None}, {"coverage": 0.6, "t99": None}, {"coverage": 0.5, "t99": None}]
    rows = [aggregate(map_a), aggregate(map_b)]
    c = combine(rows)
    # mean over maps of the map means: (0.9 + 0.5) / 2; std and count over all 5 episodes
    assert c["coverage"] == pytest.approx(0.7)
    assert c["coverage_count"] == 5
    assert c["coverage_std"] == pytest.approx(aggregate(map_a + map_b)["coverage_std"])
    # t99 only defined on map a: its mean, its two episodes
    assert c["t99"] == pytest.approx(5.0) and c["t99_count"] == 2 and c["t99_std"] == pytest.approx(1.0)
    assert combine([aggregate(map_b)])["t99"] is None
