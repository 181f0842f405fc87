"""Team metrics (permqn.evaluation.team_metrics) against hand-computed values."""

from __future__ import annotations

import math

import pytest

from permqn.evaluation.team_metrics import (TEAM_METRICS, makespan_ratio, overlap_share, team_aggregate,
                                            team_combine, team_episode_metrics)


@pytest.mark.parametrize("makespan,n_free,K,expected", [
    (99, 100, 1, 1.0), (25, 101, 4, 1.0), (50, 101, 4, 2.0), (30, 61, 2, 1.0), (10, 1, 3, 30.0), (None, 10, 2, None),
])
def test_makespan_ratio(makespan, n_free, K, expected):
    assert makespan_ratio(makespan, n_free, K) == expected


def test_overlap_share():
    assert overlap_share(5, 20) == 0.25 and overlap_share(0, 0) == 0.0


def episode(**kw):
    args = dict(n_free=41, covered=41, shared=4, makespan=20, team_steps=22, steps=[22, 18], path=[20, 12],
                energy_used=[0.5, 0.25], returned=[True, False], robot_blocks=[1, 3], bumps=[2, 5], success=True,
                returns=[10.0, 6.0])
    args.update(kw)
    return team_episode_metrics(**args)


def test_team_episode_metrics_by_hand():
    m = episode()
    assert m["coverage"] == 1.0
    assert m["makespan"] == 20 and m["makespan_ratio"] == 20 / (40 / 2) == 1.0
    assert m["steps"] == 22 and m["total_steps"] == 40
    assert m["idle_steps"] == (22 - 20) + (18 - 12) == 8 and m["idle_share"] == 8 / 40
    assert m["overlap"] == 4 / 41
    assert m["robot_blocks"] == 4 and m["bumps"] == 7
    assert m["energy_used"] == 0.375 and m["energy_used_max"] == 0.5
    assert m["returned"] == 0.5 and m["success"] == 1.0 and m["return"] == 8.0
    assert m["robot_steps"] == [22, 18] and m["robot_idle_steps"] == [2, 6] and m["robot_return"] == [10.0, 6.0]
    assert m["robots"] == 2


def test_unfinished_episode_has_no_makespan():
    m = episode(makespan=None, covered=30, success=False, returns=None)
    assert m["makespan"] is None and m["makespan_ratio"] is None and m["return"] is None
    assert m["coverage"] == 30 / 41


def test_aggregates_mean_std_count():
    eps = [episode(), episode(makespan=40, team_steps=40), episode(makespan=None, success=False)]
    agg = team_aggregate(eps)
    assert agg["makespan"] == 30 and agg["makespan_count"] == 2 and agg["makespan_std"] == 10
    assert agg["makespan_ratio"] == 1.5 and agg["success"] == pytest.approx(2 / 3)
    assert agg["steps_count"] == 3 and agg["steps"] == pytest.approx(28)
    assert set(TEAM_METRICS) <= set(agg)
    rows = [dict(agg, map="a"), dict(team_aggregate([episode(makespan=10)]), map="b")]
    comb = team_combine(rows)
    assert comb["makespan"] == (30 + 10) / 2  # mean over maps
    assert comb["makespan_count"] == 3
    pooled = (2 * 30 + 10) / 3
    assert comb["makespan_std"] == pytest.approx(math.sqrt((2 * (100 + (30 - pooled) ** 2) + (10 - pooled) ** 2) / 3))
