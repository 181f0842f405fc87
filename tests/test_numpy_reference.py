"""Cross-check of the batched torch ``CoverageEnv`` against the plain numpy one-robot reference.

``tests/numpy_reference.py`` is the obvious per-robot implementation of docs/spec.md#world and the
``permqn.envs.coverage`` observation; both are stepped with the same maps, bases and seeded actions and must
agree exactly (positions, bumps, coverage, counters, uint8 observations). A hand-computed episode
pins both to the specification itself, so an error shared by the two would still be caught.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))  # numpy_reference.py lives beside this file

from numpy_reference import NumpyCoverageEnv, from_env  # noqa: E402
from permqn.envs.coverage import CoverageEnv  # noqa: E402
from permqn.common.maps import RandomMaps, load_map, shipped_map  # noqa: E402

COMPARED = (
    "observation", "position", "state", "battery", "energy", "coverage", "free_unvisited", "new_cell",
    "bump", "at_base", "step_count", "path_length", "bumps", "revisits", "n_visited", "n_free", "t90",
    "t99", "terminated", "truncated", "done",
)


def sticky_actions(rng: np.random.Generator, steps: int, batch: int) -> np.ndarray:
    """``[steps, batch]`` actions held for 1-6 steps each, so robots travel and not only jitter."""
    out = np.empty((steps, batch), dtype=np.int64)
    for b in range(batch):
        t = 0
        while t < steps:
            n = int(rng.integers(1, 7))
            out[t:t + n, b] = rng.integers(0, 4)
            t += n
    return out


def mismatches(env: CoverageEnv, td, refs_out: list[dict]) -> list[str]:
    """Keys (with robot index) on which the torch step and the reference disagree."""
    bad = []
    for b, ref in enumerate(refs_out):
        tb = td[b] if len(env.batch_size) else td
        for key in COMPARED:
            got = tb[key].cpu().numpy().reshape(-1)
            want = np.asarray(ref[key]).reshape(-1).astype(got.dtype)
            if not np.array_equal(got, want):
                bad.append(f"robot {b} {key}: torch {got[:8]} ref {want[:8]}")
    return bad


def run_both(env: CoverageEnv, steps: int, seed: int) -> tuple[list[str], dict]:
    """Step ``env`` and one reference per robot with the same actions; return the first mismatches."""
    td = env.reset()
    refs = [from_env(env, b) for b in range(env.B)]
    out = [ref.reset() for ref in refs]
    bad = mismatches(env, td, out)
    if bad:
        return [f"reset: {m}" for m in bad], {}
    actions = sticky_actions(np.random.default_rng(seed), steps, env.B)
    seen = {"bumps": 0, "new_cells": 0, "done": False}
    for t in range(steps):
        act = torch.as_tensor(actions[t]) if len(env.batch_size) else torch.as_tensor(actions[t, 0])
        td = env.step(TensorDict({"action": act}, batch_size=env.batch_size))["next"]
        out = [ref.step(int(a)) for ref, a in zip(refs, actions[t])]
        bad = mismatches(env, td, out)
        if bad:
            return [f"step {t}: {m}" for m in bad], seen
        seen["bumps"] += sum(o["bump"] for o in out)
        seen["new_cells"] += sum(o["new_cell"] for o in out)
        seen["done"] |= any(o["done"] for o in out)
    return [], seen


MAP32 = shipped_map("random-32-32-20")


@pytest.mark.parametrize(
    "name, kwargs",
    [
        ("shipped 32x32, batch ()", dict(map_source=MAP32, batch_size=(), start=(2, 2))),
        ("shipped 32x32, batch [1]", dict(map_source=MAP32, batch_size=(1,), start=(2, 2))),
        ("shipped 32x32, batch [4], same map and start", dict(map_source=MAP32, batch_size=(4,), start=(2, 2))),
        ("random 32x32, batch [4], own maps and starts", dict(map_source=RandomMaps(32, 32, 0.2), batch_size=(4,))),
        # 9x10 fits one 11x11 view: the global view is the raw map (block size 1).
        ("random 9x10, sensor range 3", dict(map_source=RandomMaps(9, 10, 0.2), batch_size=(3,), sensor_range=3)),
        # Non-square, partial blocks at the edges (23 = 2*11 + 1), the battery empties at step 90.
        ("random 40x23, battery empties", dict(map_source=RandomMaps(40, 23, 0.25), batch_size=(2,), energy_budget=90)),
        ("random 20x20, terrain cost", dict(map_source=RandomMaps(20, 20, 0.2), batch_size=(2,), high_cost_density=0.3)),
        ("random 128x128", dict(map_source=RandomMaps(128, 128, 0.2), batch_size=(2,))),
    ],
)
def test_torch_env_matches_numpy_reference(name, kwargs):
    env = CoverageEnv(seed=3, **kwargs)
    bad, seen = run_both(env, steps=200, seed=11)
    assert not bad, f"{name}: " + "; ".join(bad[:5])
    # The episode exercised what it is meant to check.
    assert seen["bumps"] > 0 and seen["new_cells"] > 10
    if "energy_budget" in kwargs:
        assert seen["done"]


def test_cross_check_can_fail():
    """A reference that is one action out of step is reported as a mismatch."""
    env = CoverageEnv(MAP32, batch_size=(1,), start=(2, 2), seed=0)
    td = env.reset()
    ref = from_env(env, 0)
    ref.reset()
    td = env.step(TensorDict({"action": torch.tensor([1])}, batch_size=[1]))["next"]  # down: (3, 2) free
    out = ref.step(3)  # right: (2, 3) free
    bad = mismatches(env, td, [out])
    assert any("position" in m for m in bad) and any("observation" in m for m in bad)


# A 3x4 map (# = obstacle), base (1, 1):
#   . . # .
#   . . . .
#   # . . .
TINY = np.array([[0, 0, 1, 0], [0, 0, 0, 0], [1, 0, 0, 0]], dtype=bool)


def _tiny_episode_torch():
    env = CoverageEnv(TINY, batch_size=(), start=(1, 1), obs_crop=3, obs_scales=(1, 2), seed=0)
    td = env.reset()
    for a in (3, 0, 3, 3):
        td = env.step(TensorDict({"action": torch.tensor(a)}, batch_size=[]))["next"]
    return {k: td[k].numpy() for k in ("observation", "position", "bumps", "n_visited", "coverage", "battery")}


def _tiny_episode_numpy():
    ref = NumpyCoverageEnv(TINY, (1, 1), obs_crop=3, obs_scales=(1, 2))
    for a in (3, 0, 3, 3):
        out = ref.step(a)
    return out


@pytest.mark.parametrize("episode", [_tiny_episode_numpy, _tiny_episode_torch], ids=["numpy", "torch"])
def test_hand_computed_episode(episode):
    # Reset: facing up, the sensor sees (0,1) free.  right -> (1,2), new; sensor sees (1,3) free.
    # up -> (0,2) is an obstacle: bump, known obstacle.  right -> (1,3), new.  right -> off the map:
    # bump, nothing learnt.  Known map (U unknown, F free, O obstacle, V visited):
    #   U F O U
    #   U V V V
    #   U U U U
    out = episode()
    assert list(np.asarray(out["position"])) == [1, 3]
    assert int(np.asarray(out["bumps"]).reshape(-1)[0]) == 2
    assert int(np.asarray(out["n_visited"]).reshape(-1)[0]) == 3
    # n_free = 10 free cells, all reachable: coverage 3/10; budget 3 * 10 = 30, 4 used: 26/30.
    assert float(np.asarray(out["coverage"]).reshape(-1)[0]) == pytest.approx(0.3)
    assert float(np.asarray(out["battery"]).reshape(-1)[0]) == pytest.approx(26 / 30)
    obs = np.asarray(out["observation"]).astype(int)
    assert obs.shape == (16, 3, 3)  # s1: 5, s2: 4, global: 5, battery, step fraction
    z = [[0, 0, 0], [0, 0, 0], [0, 0, 0]]
    # Scale 1, crop rows 0-2, cols 2-4 (col 4 is off the map = obstacle):
    #   O U O / V V O / U U O
    expected = {
        0: [[0, 0, 0], [255, 255, 0], [0, 0, 0]],        # free
        1: [[255, 0, 255], [0, 0, 255], [0, 0, 255]],    # obstacle
        2: [[0, 0, 0], [255, 255, 0], [0, 0, 0]],        # visited
        3: z,                                            # base (1,1) is outside the crop
        4: [[0, 0, 0], [255, 255, 0], [0, 0, 0]],        # frontier: (1,2) and (1,3) touch unknowns
    }
    # Scale 2, world-aligned 2x2 blocks; the robot's block is (0, 1), window rows -1..1, cols 0..2.
    # Block (0,0) = U F / U V: free 2, obst 0, vis 1.  Block (0,1) = O U / V V: free 2, obst 1, vis 2.
    # Blocks (1,0), (1,1) = U U / off off: obst 2.  Outside the block grid: obst 4/4.
    # 2/4 * 255 = 127.5 rounds (half to even) to 128; 1/4 * 255 = 63.75 -> 64.
    expected.update({
        5: [[0, 0, 0], [128, 128, 0], [0, 0, 0]],
        6: [[255, 255, 255], [0, 64, 255], [128, 128, 255]],
        7: [[0, 0, 0], [64, 128, 0], [0, 0, 0]],
        8: [[0, 0, 0], [255, 0, 0], [0, 0, 0]],           # base block (0,0)
    })
    # Global view: block size ceil(4 / 3) = 2, window = blocks rows 0..2, cols 0..2 from the corner.
    expected.update({
        9: [[128, 128, 0], [0, 0, 0], [0, 0, 0]],
        10: [[0, 64, 255], [128, 128, 255], [255, 255, 255]],
        11: [[64, 128, 0], [0, 0, 0], [0, 0, 0]],
        12: [[0, 255, 0], [0, 0, 0], [0, 0, 0]],          # robot block (0,1)
        13: [[255, 0, 0], [0, 0, 0], [0, 0, 0]],          # base block (0,0)
        14: [[221] * 3] * 3,                              # battery 26/30 * 255 = 221
        15: [[17] * 3] * 3,                               # steps 4 / max_steps 60 * 255 = 17
    })
    for ch, plane in expected.items():
        assert obs[ch].tolist() == plane, f"channel {ch}"


def test_reference_sensor_range_stops_at_obstacle():
    # Row 0: base at (0,0), free (0,1), (0,2), obstacle (0,3), free (0,4); sensor range 4 facing right.
    grid = np.zeros((2, 5), dtype=bool)
    grid[0, 3] = True
    ref = NumpyCoverageEnv(grid, (0, 0), sensor_range=4)
    ref.step(3)  # -> (0,1), facing right: sees (0,2) free, (0,3) obstacle, stops before (0,4)
    assert ref.known[0].tolist() == [3, 3, 1, 2, 0]
    ref.step(3)  # -> (0,2)
    ref.step(3)  # bump into (0,3): stays
    assert ref.pos == (0, 2) and ref.bumps == 1 and ref.known[0, 4] == 0
