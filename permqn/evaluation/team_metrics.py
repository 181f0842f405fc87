"""Team metrics (docs/teams.md#metrics): how well K robots split the coverage of one map.

One definition, from plain numbers (:func:`team_episode_metrics`), so that the team evaluation
(:mod:`permqn.evaluation.team_episodes`) and any other consumer compute them the same way. The
aggregates over episodes and maps are :func:`permqn.evaluation.metrics.aggregate` and
:func:`~permqn.evaluation.metrics.combine` over :data:`TEAM_METRICS` (mean, std, count).
"""

from __future__ import annotations

from typing import Iterable, Mapping, Optional, Sequence

from permqn.evaluation.metrics import aggregate, combine

#: Every per-episode team metric, in the order tables print them.
TEAM_METRICS = (
    "coverage", "makespan", "makespan_ratio", "steps", "total_steps", "idle_steps", "idle_share", "overlap",
    "robot_blocks", "bumps", "energy_used", "energy_used_max", "returned", "success", "return",
)

#: The per-robot lists every episode's metrics also hold (one value per robot, robot order).
PER_ROBOT = ("robot_steps", "robot_idle_steps", "robot_energy_used", "robot_returned", "robot_return")


def makespan_ratio(makespan: Optional[float], n_free: float, robots: int) -> Optional[float]:
    """``makespan / ((n_free - 1) / K)``: the team's time to cover against a perfect split.

    A lone robot needs at least ``n_free - 1`` steps to visit ``n_free`` cells (it starts on one);
    K robots that never overlap and never wait share them, ``(n_free - 1) / K`` steps each, so 1.0
    is a perfect split (the team starts on K cells, so slightly below 1 is possible). ``None``
    when the coverage was never completed (no makespan). ``n_free - 1`` is taken as at least 1.
    """
    if makespan is None:
        return None
    return float(makespan) / (max(float(n_free) - 1.0, 1.0) / int(robots))


def overlap_share(shared: float, covered: float) -> float:
    """The share of the covered cells that more than one robot covered (0 when nothing is covered)."""
    return float(shared) / float(covered) if covered > 0 else 0.0


def team_episode_metrics(*, n_free: float, covered: float, shared: float, makespan: Optional[float],
                         team_steps: float, steps: Sequence[float], path: Sequence[float],
                         energy_used: Sequence[float], returned: Sequence[bool], robot_blocks: Sequence[float],
                         bumps: Sequence[float], success: bool, returns: Optional[Sequence[float]] = None) -> dict:
    """The metrics of one team episode.

    Args:
        n_free: coverable cells of the map.
        covered: cells covered by the team (the union).
        shared: covered cells that more than one robot covered.
        makespan: steps until the union coverage was complete (``None``: never).
        team_steps: steps of the team's episode.
        steps: per robot, the steps it acted (until its own episode ended).
        path: per robot, its moves.
        energy_used: per robot, the fraction of its battery used (charges aside).
        returned: per robot, at its base at the end.
        robot_blocks: per robot, moves another robot blocked.
        bumps: per robot, bumps (blocked moves included).
        success: the team's success (coverage complete, and with a mission every robot home).
        returns: per robot, the sum of its rewards (``None``: not recorded).

    Returns:
        ``coverage`` (covered / n_free), ``makespan``, ``makespan_ratio`` (:func:`makespan_ratio`),
        ``steps`` (the team's), ``total_steps`` (sum over robots), ``idle_steps`` (sum over robots
        of the steps without a move: bumps, blocked moves, docking, charging), ``idle_share``
        (idle / total), ``overlap`` (:func:`overlap_share`), ``robot_blocks`` and ``bumps``
        (sums), ``energy_used`` (mean over robots) and ``energy_used_max``, ``returned`` (share of
        robots at their base), ``success`` (0/1), ``return`` (mean over robots, when recorded),
        ``n_free``, ``robots``, and the per-robot lists of :data:`PER_ROBOT`.
    """
    K = len(steps)
    idle = [float(s) - float(p) for s, p in zip(steps, path)]
    total = float(sum(steps))
    out = {
        "coverage": float(covered) / max(float(n_free), 1.0),
        "makespan": None if makespan is None else float(makespan),
        "makespan_ratio": makespan_ratio(makespan, n_free, K),
        "steps": float(team_steps),
        "total_steps": total,
        "idle_steps": float(sum(idle)),
        "idle_share": float(sum(idle)) / total if total > 0 else 0.0,
        "overlap": overlap_share(shared, covered),
        "robot_blocks": float(sum(robot_blocks)),
        "bumps": float(sum(bumps)),
        "energy_used": sum(float(e) for e in energy_used) / K,
        "energy_used_max": max(float(e) for e in energy_used),
        "returned": sum(float(bool(r)) for r in returned) / K,
        "success": float(bool(success)),
        "return": None if returns is None else sum(float(r) for r in returns) / K,
        "n_free": float(n_free),
        "robots": K,
        "robot_steps": [float(s) for s in steps],
        "robot_idle_steps": idle,
        "robot_energy_used": [float(e) for e in energy_used],
        "robot_returned": [float(bool(r)) for r in returned],
        "robot_return": None if returns is None else [float(r) for r in returns],
    }
    return out


def team_aggregate(episodes: Iterable[Mapping]) -> dict:
    """Mean, std and count of every :data:`TEAM_METRICS` entry over episodes (``None`` skipped)."""
    return aggregate(episodes, keys=TEAM_METRICS)


def team_combine(per_map: Iterable[Mapping]) -> dict:
    """The aggregate over maps of per-map team rows (:func:`permqn.evaluation.metrics.combine`)."""
    return combine(per_map, keys=TEAM_METRICS)
