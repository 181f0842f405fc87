"""A plain one-robot numpy implementation of :class:`permqn.envs.coverage.CoverageEnv`'s step and observation.

This is the *obvious* implementation, written to be easy to check against docs/spec.md#world and the
``permqn.envs.coverage`` module docstring, not to be fast: one robot per object, Python ``if``/``for`` for
the move, the bump and the sensor, and every pooled view recomputed from the known map at every
step (``reshape``/``sum`` over the whole map) instead of being maintained incrementally. It is owned by
the tests (it is the oracle of a test, so it lives beside it) and serves two purposes:

* a cross-check of the batched torch env (``tests/test_numpy_reference.py`` steps both with the same
  maps, starts and actions and requires identical positions, bumps, coverage and observations);
* the one-env-at-a-time baseline of ``bench/env_throughput.py``.

Covered: moves, bumps (the blocking in-map cell becomes known obstacle), the ``sensor_range`` sensor
(cells ahead in the heading direction, stopping at the first obstacle), visiting, unit or per-cell
(terrain) energy costs, battery, step counters, ``t90``/``t99``, termination/truncation flags,
``free_unvisited``, the tabular ``state`` (``"position"`` encoding) and the full observation.

Not covered (on purpose): rewards (the torch env's reward comes from the pure functions of
``permqn.paper.rewards``, tested on their own; this class returns none), dynamic obstacles (off by
default), the ``position_neighbours`` state encoding, random map/start drawing (the caller gives the
map and the base) and resets after an episode ends (``step`` keeps stepping, like the torch env's
``step`` does when nobody resets it).

Arithmetic that feeds the uint8 observation is done in float32 in the same order as the torch env,
so that rounding (half to even, as ``torch.round``) gives bit-identical bytes.
"""

from __future__ import annotations

from collections import deque
from typing import Optional, Sequence

import numpy as np

UNKNOWN, FREE, OBSTACLE, VISITED = 0, 1, 2, 3
#: (d_row, d_col) of the actions 0 = up, 1 = down, 2 = left, 3 = right.
MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))
F32 = np.float32


def reachable(obstacle: np.ndarray, base: tuple[int, int]) -> np.ndarray:
    """Free cells 4-connected to ``base`` (a breadth-first search, written out)."""
    H, W = obstacle.shape
    seen = np.zeros((H, W), dtype=bool)
    seen[base] = True
    queue = deque([base])
    while queue:
        r, c = queue.popleft()
        for dr, dc in MOVES:
            rr, cc = r + dr, c + dc
            if 0 <= rr < H and 0 <= cc < W and not obstacle[rr, cc] and not seen[rr, cc]:
                seen[rr, cc] = True
                queue.append((rr, cc))
    return seen


class NumpyCoverageEnv:
    """One robot on one map, stepped with plain numpy (see the module docstring for the scope).

    Args:
        obstacle: bool ``[H, W]``, True = obstacle (the true map).
        base: the base (start) cell ``(row, col)``; must be free.
        sensor_range: cells revealed ahead of the robot, stopping at the first obstacle.
        energy_budget: energy units; ``None`` = ``budget_factor * n_free`` (as the torch env).
        budget_factor: see ``energy_budget``.
        max_steps: truncation horizon; ``None`` = ``ceil(2 * budget)`` (as the torch env).
        obs_crop: side ``L`` of every view (odd).
        obs_scales: block sizes of the robot-centred views.
        obs_global: add the whole-map view (block size ``ceil(max(H, W) / L)``).
        inside: bool ``[H, W]`` of cells that belong to the map (False = padding, known obstacle
            from the start); ``None`` = all inside.
        terrain_cost: float ``[H, W]`` energy drained by entering each cell; ``None`` = 1 everywhere.
            A bump always costs 1.
        return_to_base: full coverage terminates only with the robot back at the base.
    """

    def __init__(
        self,
        obstacle: np.ndarray,
        base: Sequence[int],
        *,
        sensor_range: int = 1,
        energy_budget: Optional[float] = None,
        budget_factor: float = 3.0,
        max_steps: Optional[int] = None,
        obs_crop: int = 11,
        obs_scales: Sequence[int] = (1, 3, 9),
        obs_global: bool = True,
        inside: Optional[np.ndarray] = None,
        terrain_cost: Optional[np.ndarray] = None,
        return_to_base: bool = False,
    ):
        self.obstacle = np.asarray(obstacle, dtype=bool)
        self.H, self.W = self.obstacle.shape
        self.base = (int(base[0]), int(base[1]))
        if self.obstacle[self.base]:
            raise ValueError(f"base {self.base} is on an obstacle")
        self.sensor_range = int(sensor_range)
        self.return_to_base = bool(return_to_base)
        self.L = int(obs_crop)
        self.obs_scales = tuple(int(s) for s in obs_scales)
        self.obs_global = bool(obs_global)
        self.global_scale = max(1, -(-max(self.H, self.W) // self.L))
        self.inside = np.ones((self.H, self.W), bool) if inside is None else np.asarray(inside, bool)
        self.cost = (np.ones((self.H, self.W), F32) if terrain_cost is None
                     else np.asarray(terrain_cost, F32))
        self.coverable = reachable(self.obstacle, self.base)
        self.n_free = int(self.coverable.sum())
        self.budget = F32(energy_budget) if energy_budget is not None else F32(budget_factor) * F32(self.n_free)
        self.max_steps = int(max_steps) if max_steps is not None else int(np.ceil(F32(2) * self.budget))
        self.reset()

    # ------------------------------------------------------------------------------------------

    def reset(self) -> dict:
        """Start the episode: robot at the base facing up, the base visited, one sensor reading."""
        # The robot's knowledge: one cell code per cell (VISITED implies known free).
        self.known = np.where(self.inside, UNKNOWN, OBSTACLE).astype(np.int8)
        self.known[self.base] = VISITED
        self.pos = self.base
        self.heading = 0
        self.energy = self.budget
        self.steps = self.path = self.bumps = self.revisits = 0
        self.n_visited = 1
        self.t90 = self.t99 = -1
        self._sense()
        self._mark_t()
        return self._result(new_cell=True, bump=False, terminated=False, truncated=False)

    def step(self, action: int) -> dict:
        """Take one action (0 up, 1 down, 2 left, 3 right) and return the new state (no reward)."""
        dr, dc = MOVES[int(action)]
        r, c = self.pos[0] + dr, self.pos[1] + dc
        on_grid = 0 <= r < self.H and 0 <= c < self.W
        bump = not on_grid or bool(self.obstacle[r, c])
        new_cell = False
        if bump:
            if on_grid:
                self._learn(r, c, OBSTACLE)
            self.bumps += 1
            cost = F32(1)
        else:
            self.pos = (r, c)
            self.path += 1
            if self.known[r, c] == VISITED:
                self.revisits += 1
            else:
                self.known[r, c] = VISITED
                self.n_visited += 1
                new_cell = True
            cost = self.cost[r, c]
        self.heading = int(action)
        self.energy = max(F32(self.energy - cost), F32(0))
        self.steps += 1
        self._sense()
        self._mark_t()
        full = self.n_visited >= self.n_free
        empty = self.energy <= 0
        if self.return_to_base:
            full = full and self.pos == self.base
        terminated = full or empty
        truncated = self.steps >= self.max_steps and not terminated
        return self._result(new_cell=new_cell, bump=bump, terminated=terminated, truncated=truncated)

    # ------------------------------------------------------------------------------------------

    def _learn(self, r: int, c: int, code: int) -> None:
        """Record a sensed/bumped cell; a visited cell stays visited."""
        if self.known[r, c] != VISITED:
            self.known[r, c] = code

    def _sense(self) -> None:
        dr, dc = MOVES[self.heading]
        for k in range(1, self.sensor_range + 1):
            r, c = self.pos[0] + k * dr, self.pos[1] + k * dc
            if not (0 <= r < self.H and 0 <= c < self.W):
                break
            if self.obstacle[r, c]:
                self._learn(r, c, OBSTACLE)
                break
            self._learn(r, c, FREE)

    def _mark_t(self) -> None:
        cov = F32(self.n_visited) / F32(max(self.n_free, 1))
        if self.t90 < 0 and cov >= F32(0.9 - 1e-9):
            self.t90 = self.steps
        if self.t99 < 0 and cov >= F32(0.99 - 1e-9):
            self.t99 = self.steps

    def _result(self, *, new_cell: bool, bump: bool, terminated: bool, truncated: bool) -> dict:
        r, c = self.pos
        free_unvisited = []
        for dr, dc in MOVES:
            rr, cc = r + dr, c + dc
            free_unvisited.append(0 <= rr < self.H and 0 <= cc < self.W and self.known[rr, cc] == FREE)
        return {
            "observation": self.observation(),
            "position": np.array(self.pos, dtype=np.int64),
            "state": r * self.W + c,
            "battery": self.battery(),
            "energy": self.energy,
            "coverage": F32(self.n_visited) / F32(max(self.n_free, 1)),
            "free_unvisited": np.array(free_unvisited),
            "new_cell": new_cell,
            "bump": bump,
            "at_base": self.pos == self.base,
            "step_count": self.steps,
            "path_length": self.path,
            "bumps": self.bumps,
            "revisits": self.revisits,
            "n_visited": self.n_visited,
            "n_free": self.n_free,
            "t90": self.t90,
            "t99": self.t99,
            "terminated": terminated,
            "truncated": truncated,
            "done": terminated or truncated,
        }

    def battery(self) -> np.float32:
        return F32(min(max(F32(self.energy / self.budget), F32(0)), F32(1)))

    # ------------------------------------------------------------------------------------------
    # observation
    # ------------------------------------------------------------------------------------------

    def _padded(self, pad: int) -> np.ndarray:
        """The known map with ``pad`` cells of OBSTACLE around it (off-map counts as obstacle)."""
        return np.pad(self.known, pad, constant_values=OBSTACLE)

    def _block_counts(self, s: int, pad_blocks: int) -> np.ndarray:
        """Free/obstacle/visited counts ``[3, Hs + 2p, Ws + 2p]`` of world-aligned ``s x s`` blocks.

        Cells beyond the map (in the last, partial blocks) count as obstacle; ``pad_blocks`` whole
        blocks of obstacle surround the block grid, so any window can be sliced out directly.
        """
        Hs, Ws = -(-self.H // s), -(-self.W // s)
        k = np.full((Hs * s, Ws * s), OBSTACLE, dtype=np.int8)
        k[:self.H, :self.W] = self.known
        chans = np.stack([(k == FREE) | (k == VISITED), k == OBSTACLE, k == VISITED])
        counts = chans.reshape(3, Hs, s, Ws, s).sum(axis=(2, 4)).astype(F32)
        p = pad_blocks
        out = np.zeros((3, Hs + 2 * p, Ws + 2 * p), F32)
        out[1] = s * s  # padding blocks: all obstacle
        out[:, p:p + Hs, p:p + Ws] = counts
        return out

    def _block_view(self, s: int, top: int, left: int, with_robot: bool) -> list[np.ndarray]:
        """Free/obstacle/visited fractions (and robot/base indicators) of ``L x L`` blocks.

        ``top``/``left`` are the block coordinates of the window's first row and column.
        """
        L = self.L
        pad = L  # enough padding blocks for any window that contains the robot's block
        counts = self._block_counts(s, pad)
        win = counts[:, top + pad:top + pad + L, left + pad:left + pad + L]
        s2 = F32(s * s)
        planes = [win[0] / s2, win[1] / s2, win[2] / s2]
        rows = np.arange(top, top + L)[:, None]
        cols = np.arange(left, left + L)[None, :]
        if with_robot:
            planes.append(((rows == self.pos[0] // s) & (cols == self.pos[1] // s)).astype(F32))
        planes.append(((rows == self.base[0] // s) & (cols == self.base[1] // s)).astype(F32))
        return planes

    def _local_view(self) -> list[np.ndarray]:
        """Scale 1: free, obstacle, visited, base and frontier of the ``L x L`` crop."""
        L, h = self.L, self.L // 2
        r, c = self.pos
        # Crop with a one-cell border (for the frontier's neighbours); crop cell (i, j) is map cell
        # (r - h - 1 + i, c - h - 1 + j).
        k = self._padded(h + 1)[r:r + L + 2, c:c + L + 2]
        free = (k == FREE) | (k == VISITED)
        unknown = k == UNKNOWN
        nb_unknown = unknown[:-2, 1:-1] | unknown[2:, 1:-1] | unknown[1:-1, :-2] | unknown[1:-1, 2:]
        inner = k[1:-1, 1:-1]
        base = np.zeros((L, L), F32)
        br, bc = self.base[0] - (r - h), self.base[1] - (c - h)
        if 0 <= br < L and 0 <= bc < L:
            base[br, bc] = 1
        frontier = free[1:-1, 1:-1] & nb_unknown
        return [free[1:-1, 1:-1].astype(F32), (inner == OBSTACLE).astype(F32),
                (inner == VISITED).astype(F32), base, frontier.astype(F32)]

    def observation(self) -> np.ndarray:
        """The network input, uint8 ``[C, L, L]`` (fractions 0-1 as 0-255), channels as the env's."""
        L, h = self.L, self.L // 2
        r, c = self.pos
        planes: list[np.ndarray] = []
        for s in self.obs_scales:
            if s == 1:
                planes += self._local_view()
            else:
                planes += self._block_view(s, r // s - h, c // s - h, with_robot=False)
        if self.obs_global:
            planes += self._block_view(self.global_scale, 0, 0, with_robot=True)
        planes.append(np.full((L, L), self.battery(), F32))
        frac = min(max(F32(self.steps) / F32(max(self.max_steps, 1)), F32(0)), F32(1))
        planes.append(np.full((L, L), frac, F32))
        obs = np.stack(planes).astype(F32) * F32(255)
        return np.round(obs).astype(np.uint8)


def from_env(env, b: int, **kwargs) -> NumpyCoverageEnv:
    """A reference env with robot ``b``'s current map and base from a reset :class:`CoverageEnv`.

    The torch env's settings (sensor range, budget, views) are copied; ``kwargs`` override them.
    """
    inside = env._inside[b].cpu().numpy()
    settings = dict(
        sensor_range=env.sensor_range,
        energy_budget=env.fixed_budget,
        budget_factor=env.budget_factor,
        max_steps=env.fixed_max_steps,
        obs_crop=env.obs_crop,
        obs_scales=env.obs_scales,
        obs_global=env.obs_global,
        inside=inside,
        terrain_cost=env._cost[b].cpu().numpy(),
        return_to_base=env.return_to_base,
    )
    settings.update(kwargs)
    return NumpyCoverageEnv(env.true_map[b].cpu().numpy(), tuple(env.base[b].tolist()), **settings)
