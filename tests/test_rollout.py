"""The rollout teacher (permqn.learners.rollout) on hand-made maps with hand-computed costs."""

import numpy as np
import pytest
import torch

from permqn.envs.coverage import CoverageEnv
from permqn.common.maps import RandomMaps
from permqn.world import kernels

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed (or PERMQN_FUSED=0)")

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3


def _corridor(start_col: int, length: int = 7, **kwargs) -> CoverageEnv:
    env = CoverageEnv(np.zeros((1, length), dtype=bool), batch_size=(1,), seed=0, start=(0, start_col), **kwargs)
    env.reset()
    return env


def test_corridor_costs_are_the_hand_computed_walks():
    from permqn.learners.rollout import rollout_costs

    env = _corridor(2)  # cells 0..6, the robot at 2: 6 cells left to visit
    # left first: cells 1, 0 (2 steps), then back right to 6 (6 steps) = 8; right first: 3..6 (4 steps),
    # then back to 0 (6 steps) = 10; up first: a bump (1 step), then the Warnsdorff choice: 1 then 0
    # (cell 1 has one open neighbour, cell 3 has one too: the tie goes to the current heading, up,
    # then action order: left), then back to 6: 1 + 8 = 9
    cost = rollout_costs(env.world, torch.tensor([0, 0, 0]), torch.tensor([LEFT, RIGHT, UP]))
    assert cost.tolist() == [8, 10, 9]


def test_rollout_that_runs_out_of_energy_pays_for_the_cells_left():
    from permqn.learners.rollout import rollout_costs

    env = _corridor(2, energy_budget=3.0)  # 3 steps of energy: left, left, then one step right
    cost = rollout_costs(env.world, torch.tensor([0]), torch.tensor([LEFT]))
    assert cost.tolist() == [3 + 2 * 4]  # cells 3..6 never visited


def test_nothing_left_costs_nothing():
    from permqn.learners.rollout import rollout_costs

    env = CoverageEnv(np.zeros((1, 1), dtype=bool), batch_size=(1,), seed=0, start=(0, 0))
    env.reset()
    assert rollout_costs(env.world, torch.tensor([0]), torch.tensor([LEFT])).tolist() == [0]


def test_teacher_keeps_the_shorter_of_tied_guide_moves():
    from permqn.learners.rollout import rollout_teacher

    env = _corridor(2, obs_guide=True)
    td = env.fast_step(torch.tensor([UP]))  # a bump: the robot stays at 2 and both sides are open
    labels, flag = rollout_teacher()(env, td)
    assert flag.tolist() == [True]
    assert labels[0, :4].tolist() == [False, False, True, False]  # left (8) beats right (10)


def _random_walk(batch: int, seed: int, steps: int):
    """``(env, td)`` along a random walk of ``batch`` robots on small generated maps, episodes reset
    as they end."""
    from tensordict import TensorDict

    env = CoverageEnv(RandomMaps((6, 12), (6, 12), (0.0, 0.3)), batch_size=(batch,), seed=seed, obs_guide=True)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(steps):
        yield env, td
        td = env.fast_step(torch.randint(0, 4, (batch,), generator=gen))
        done = td["done"].reshape(batch)
        if bool(done.any()):
            td = env._reset(TensorDict({"_reset": done.reshape(batch, 1)}, batch_size=[batch]))


@pytest.mark.parametrize("batch", [1, 16])
def test_teachers_label_the_guide_moves(batch):
    """The label teacher: every label is one of the guide's moves, a robot with one guide move gets
    exactly it. The cost teacher: exactly the tied guide moves carry a cost, centred over them."""
    from permqn.learners.rollout import rollout_cost_teacher, rollout_teacher

    teach, cost_teach = rollout_teacher(), rollout_cost_teacher()
    for env, td in _random_walk(batch, seed=1, steps=30):
        labels, flag = teach(env, td)
        guide = env.guide_moves()
        tie = guide.sum(-1) >= 2
        assert not bool((labels[:, :4] & ~guide).any())
        single = guide.sum(-1) == 1
        assert torch.equal(labels[single, :4], guide[single])
        assert torch.equal(flag, tie)
        assert bool(labels[guide.any(-1)].any(-1).all())
        costs, cflag = cost_teach(env, td)
        assert torch.equal(cflag, tie)
        assert torch.equal(~torch.isnan(costs[:, :4]), guide & tie[:, None])
        assert torch.allclose(torch.nan_to_num(costs).sum(-1), torch.zeros(batch), atol=1e-4)


@pytest.mark.parametrize("margin, expected", [(-1, LEFT), (1, LEFT), (2, RIGHT), (5, RIGHT)])
def test_margin_keeps_the_base_pick_unless_a_rollout_beats_it_by_more(margin, expected):
    from permqn.learners.rollout import base_choice, rollout_teacher

    env = _corridor(2, obs_guide=True)
    td = env.fast_step(torch.tensor([UP]))
    env.world.heading[0] = RIGHT  # Warnsdorff's rule now picks right (same open counts, the heading)
    guide = env.guide_moves()
    assert base_choice(env.world, guide).tolist() == [RIGHT]
    labels, _ = rollout_teacher(margin=margin)(env, td)  # rollouts: left 8 steps, right 10
    assert labels[0, :4].nonzero().flatten().tolist() == [expected]


def test_cost_teacher_gives_centred_costs_of_the_tied_moves():
    """The corridor: left 8 steps, right 10; centred over the two guide moves: -1 and +1."""
    from permqn.learners.rollout import rollout_cost_teacher

    env = _corridor(2, obs_guide=True)
    td = env.fast_step(torch.tensor([UP]))
    costs, flag = rollout_cost_teacher()(env, td)
    assert flag.tolist() == [True]
    assert costs[0, LEFT].item() == -1.0 and costs[0, RIGHT].item() == 1.0
    assert torch.isnan(costs[0, [UP, DOWN]]).all()


def test_region_rollout_costs_are_the_hand_computed_walks():
    from permqn.learners.rollout import region_rollout_costs

    env = _corridor(14, length=16)  # regions of 8 cells: 0 = cols 0-7, 1 = cols 8-15; 15 cells to visit
    # region 1 (the robot's own): cell 15 first (no open neighbour of its own), then back left to 0:
    # 1 + 15 = 16. Region 0: the planned path 13, 12, ..., 8 (6 steps) until a cell of region 0 is
    # adjacent, then Warnsdorff's rule down to 0 (8 steps), then back to 15 (15 steps) = 29.
    bounds = np.array([[0, 1, 8, 16], [0, 1, 0, 8]])
    assert region_rollout_costs(env.world, [0, 0], bounds, step_cap=256).tolist() == [16, 29]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_region_rollout_of_the_nearest_region_is_warnsdorffs_episode(seed):
    """At an episode's first decision the nearest region's rollout walks warnsdorff's whole episode."""
    from permqn.envs.regions import RegionExplorer
    from permqn.evaluation.episodes import run_episodes
    from permqn.learners.rollout import region_rollout_costs
    from permqn.planners import make_baseline

    grid = RandomMaps(20, 20, 0.2).sample(1, torch.Generator().manual_seed(seed))[0]
    env = CoverageEnv(grid, batch_size=(3,), seed=seed, budget_factor=3.0)
    env.reset()
    explorer = RegionExplorer(env.H, env.W, 8)
    bounds = np.array([explorer.bounds(explorer.nearest_region(env.world.codes[b].numpy(), env.world.pos[b].tolist()))
                       for b in range(3)])
    predicted = region_rollout_costs(env.world, [0, 1, 2], bounds, step_cap=256).tolist()
    other = CoverageEnv(grid, batch_size=(3,), seed=seed, budget_factor=3.0, include_known_map=True)
    finals, _ = run_episodes(other, make_baseline("warnsdorff", other))
    assert predicted == [int(f["steps"]) for f in finals]
