"""The strongest simple alternative to the batched env: a lean one-robot numpy step, as a user would write it.

One robot, one map, numpy state: move, bump (the blocking cell becomes a known obstacle), a forward
sensor of ``sensor_range`` cells stopping at the first obstacle, the visited mark, and a 5-channel
full-map uint8 observation (known free, known obstacle, visited, unknown, robot) written into a
preallocated buffer. No reward, no pooled views, no TensorDict: it is the floor a batched world has
to beat (``bench/env_throughput.py`` reports the ratio).
"""

from __future__ import annotations

import numpy as np

UNKNOWN, FREE, OBSTACLE = 0, 1, 2
MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))


class LeanRobot:
    """One robot on ``obstacle`` (bool ``[H, W]``) starting at ``base``."""

    def __init__(self, obstacle: np.ndarray, base: tuple[int, int], sensor_range: int = 1):
        self.obstacle = np.asarray(obstacle, dtype=bool)
        self.H, self.W = self.obstacle.shape
        self.known = np.zeros((self.H, self.W), dtype=np.int8)
        self.visited = np.zeros((self.H, self.W), dtype=bool)
        self.r, self.c = int(base[0]), int(base[1])
        self.known[self.r, self.c] = FREE
        self.visited[self.r, self.c] = True
        self.sensor_range = int(sensor_range)
        self.obs = np.zeros((5, self.H, self.W), dtype=np.uint8)
        self.steps = self.bumps = self.n_visited = 0

    def step(self, action: int) -> np.ndarray:
        dr, dc = MOVES[action]
        r, c = self.r + dr, self.c + dc
        new_cell = False
        if 0 <= r < self.H and 0 <= c < self.W and not self.obstacle[r, c]:
            self.r, self.c = r, c
            if not self.visited[r, c]:
                self.visited[r, c] = True
                self.known[r, c] = FREE
                self.n_visited += 1
                new_cell = True
        else:
            self.bumps += 1
            if 0 <= r < self.H and 0 <= c < self.W and not self.visited[r, c]:
                self.known[r, c] = OBSTACLE
        for k in range(1, self.sensor_range + 1):
            sr, sc = self.r + k * dr, self.c + k * dc
            if not (0 <= sr < self.H and 0 <= sc < self.W):
                break
            if self.obstacle[sr, sc]:
                if not self.visited[sr, sc]:
                    self.known[sr, sc] = OBSTACLE
                break
            if not self.visited[sr, sc]:
                self.known[sr, sc] = FREE
        self.steps += 1
        obs = self.obs
        np.equal(self.known, FREE, out=obs[0].view(bool))
        np.equal(self.known, OBSTACLE, out=obs[1].view(bool))
        obs[2] = self.visited
        np.equal(self.known, UNKNOWN, out=obs[3].view(bool))
        obs[4].fill(0)
        obs[4, self.r, self.c] = 1
        self.new_cell = new_cell
        return obs
