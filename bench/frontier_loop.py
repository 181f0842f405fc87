"""A plain-Python nearest-frontier simulator: the yardstick of single-robot evaluation speed.

One robot, Python lists for the true map and the known map, a breadth-first search from the robot
at *every* step (to the nearest cell that is neither visited nor a known obstacle, through cells not
known to be obstacles), one move along it, the forward sensor, until every coverable cell is visited
or the energy budget (``budget_factor * n_free``) is spent. It is what a user would write in an
afternoon; ``bench/env_throughput.py --big-map`` times ``eval.py``'s single-robot path against it on
the same map and start.
"""

from __future__ import annotations

from collections import deque

UNKNOWN, FREE, OBSTACLE, VISITED = 0, 1, 2, 3
MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))


def run_frontier(obstacle, base: tuple[int, int], n_free: int, budget_factor: float = 3.0,
                 sensor_range: int = 1) -> dict:
    """One episode; returns ``{"steps", "visited", "n_free"}``.

    Args:
        obstacle: bool ``[H, W]`` (nested lists or numpy).
        base: start cell.
        n_free: coverable cells (the component of ``base``).
    """
    H, W = len(obstacle), len(obstacle[0])
    wall = [bool(v) for row in obstacle for v in row]
    known = [UNKNOWN] * (H * W)
    pos = base[0] * W + base[1]
    known[pos] = VISITED
    visited = 1
    heading = 0
    steps = 0
    budget = int(budget_factor * n_free)

    def sense(p, a):
        dr, dc = MOVES[a]
        r, c = divmod(p, W)
        for k in range(1, sensor_range + 1):
            rr, cc = r + k * dr, c + k * dc
            if not (0 <= rr < H and 0 <= cc < W):
                return
            q = rr * W + cc
            if wall[q]:
                known[q] = OBSTACLE
                return
            if known[q] == UNKNOWN:
                known[q] = FREE

    sense(pos, heading)
    while visited < n_free and steps < budget:
        # Breadth-first search to the nearest open cell (unknown or known free).
        parent = {pos: -1}
        queue = deque([pos])
        goal = -1
        while queue:
            p = queue.popleft()
            r, c = divmod(p, W)
            for a, (dr, dc) in enumerate(MOVES):
                rr, cc = r + dr, c + dc
                if 0 <= rr < H and 0 <= cc < W:
                    q = rr * W + cc
                    if q in parent or known[q] == OBSTACLE:
                        continue
                    parent[q] = p
                    if known[q] in (UNKNOWN, FREE):
                        goal = q
                        break
                    queue.append(q)
            if goal >= 0:
                break
        if goal < 0:
            break
        while parent[goal] != pos:
            goal = parent[goal]
        a = MOVES.index((goal // W - pos // W, goal % W - pos % W))
        steps += 1
        heading = a
        if wall[goal]:
            known[goal] = OBSTACLE
        else:
            pos = goal
            if known[pos] != VISITED:
                known[pos] = VISITED
                visited += 1
        sense(pos, heading)
    return {"steps": steps, "visited": visited, "n_free": n_free}
