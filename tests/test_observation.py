"""The network input ("observation") of CoverageEnv on hand-made maps, channel by channel.

Values are uint8 = round(255 * fraction) (torch rounds half to even: 127.5 -> 128).
"""

import numpy as np
import pytest
import torch

from permqn.envs.coverage import CoverageEnv, observation_channels


def _obs(env, td):
    return {name: td["observation"][0, i].tolist() for i, name in enumerate(env.channel_names)}


def test_channel_names_default_views():
    names = observation_channels((1, 3, 9), True)
    # 5 (scale 1, with frontier) + 4 + 4 (scales 3, 9) + 5 (global) + battery + step fraction = 20
    assert len(names) == 20
    assert names[:5] == ["s1/free", "s1/obstacle", "s1/visited", "s1/base", "s1/frontier"]
    assert names[-2:] == ["battery", "step_fraction"]
    assert observation_channels((1,), False) == [
        "s1/free", "s1/obstacle", "s1/visited", "s1/base", "s1/frontier", "battery", "step_fraction"]


def _map5():
    grid = np.zeros((5, 5), dtype=bool)
    grid[1, 1] = True  # one obstacle, up-left of the base
    return grid


def test_local_view_after_reset_and_a_bump():
    env = CoverageEnv(_map5(), batch_size=[1], start=(2, 2), obs_crop=3, obs_scales=(1,), obs_global=False)
    td = env.reset()
    o = _obs(env, td)
    # Known after reset: base (2,2) visited; heading up, the sensor reveals (1,2) free.
    # The 3x3 crop covers rows 1..3, cols 1..3: (1,2) -> [0][1], (2,2) -> [1][1].
    assert o["s1/free"] == [[0, 255, 0], [0, 255, 0], [0, 0, 0]]
    assert o["s1/obstacle"] == [[0] * 3] * 3  # the obstacle at (1,1) is not known yet
    assert o["s1/visited"] == [[0, 0, 0], [0, 255, 0], [0, 0, 0]]
    assert o["s1/base"] == [[0, 0, 0], [0, 255, 0], [0, 0, 0]]
    # frontier = known free with an unknown 4-neighbour: both known cells are
    assert o["s1/frontier"] == [[0, 255, 0], [0, 255, 0], [0, 0, 0]]
    assert o["battery"] == [[255] * 3] * 3
    assert o["step_fraction"] == [[0] * 3] * 3

    td = env.step(td.set("action", torch.tensor([2])))["next"]  # left to (2,1); senses (2,0) free
    td = env.step(td.set("action", torch.tensor([0])))["next"]  # up: bump into (1,1)
    o = _obs(env, td)
    # crop rows 1..3, cols 0..2: [i][j] = cell (1+i, j)
    assert o["s1/free"] == [[0, 0, 255], [255, 255, 255], [0, 0, 0]]
    assert o["s1/obstacle"] == [[0, 255, 0], [0, 0, 0], [0, 0, 0]]
    assert o["s1/visited"] == [[0, 0, 0], [0, 255, 255], [0, 0, 0]]
    assert o["s1/base"] == [[0, 0, 0], [0, 0, 255], [0, 0, 0]]
    # (2,1) still has the unknown (3,1) below it; every known free cell touches an unknown one
    assert o["s1/frontier"] == [[0, 0, 255], [255, 255, 255], [0, 0, 0]]
    # n_free = 24, budget 3 * 24 = 72, 2 used: 70/72 * 255 = 247.9 -> 248
    assert o["battery"] == [[248] * 3] * 3
    # max_steps = 2 * 72 = 144: 2/144 * 255 = 3.54 -> 4
    assert o["step_fraction"] == [[4] * 3] * 3


def test_off_map_reads_as_obstacle():
    env = CoverageEnv(np.zeros((4, 4), dtype=bool), batch_size=[1], start=(0, 0), obs_crop=3,
                      obs_scales=(1,), obs_global=False)
    o = _obs(env, env.reset())
    # crop rows -1..1, cols -1..1: row 0 and col 0 of the crop are off the map
    assert o["s1/obstacle"] == [[255, 255, 255], [255, 0, 0], [255, 0, 0]]
    # heading up from row 0: the sensed cell is off the map, so only the base is known free
    assert o["s1/free"] == [[0, 0, 0], [0, 255, 0], [0, 0, 0]]


def test_coarse_and_global_views_with_partial_blocks():
    env = CoverageEnv(np.zeros((5, 5), dtype=bool), batch_size=[1], start=(1, 1), obs_crop=3,
                      obs_scales=(3,), obs_global=True)
    assert env.channel_names == observation_channels((3,), True)
    o = _obs(env, env.reset())
    # Known: base (1,1) visited and (0,1) sensed free.
    # Scale 3: blocks of 3x3 cells; the 5x5 map has 2x2 blocks with areas 9, 6 / 6, 4.
    # The crop of blocks is centred on block (0,0): crop [1][1] = block (0,0).
    # Free 2/9 -> 56.7 -> 57; visited 1/9 -> 28.3 -> 28.
    assert o["s3/free"] == [[0, 0, 0], [0, 57, 0], [0, 0, 0]]
    assert o["s3/visited"] == [[0, 0, 0], [0, 28, 0], [0, 0, 0]]
    assert o["s3/base"] == [[0, 0, 0], [0, 255, 0], [0, 0, 0]]
    # Off-grid blocks are obstacle (255); the part of a block outside the map counts as obstacle:
    # block (0,1) area 6 -> 3/9 -> 85; block (1,1) area 4 -> 5/9 -> 141.7 -> 142.
    assert o["s3/obstacle"] == [[255, 255, 255], [255, 0, 85], [255, 85, 142]]
    # Global view: ceil(5 / 3) = 2-cell blocks, 3x3 of them, areas rows [2, 2, 1] x cols [2, 2, 1].
    # Block (0,0): free 2/4 -> 127.5 -> 128, visited 1/4 -> 63.75 -> 64.
    assert o["global/free"] == [[128, 0, 0], [0, 0, 0], [0, 0, 0]]
    assert o["global/visited"] == [[64, 0, 0], [0, 0, 0], [0, 0, 0]]
    # out-of-map share: area 2 -> 2/4 -> 128; area 1 -> 3/4 -> 191.25 -> 191
    assert o["global/obstacle"] == [[0, 0, 128], [0, 0, 128], [128, 128, 191]]
    assert o["global/robot"] == [[255, 0, 0], [0, 0, 0], [0, 0, 0]]
    assert o["global/base"] == [[255, 0, 0], [0, 0, 0], [0, 0, 0]]


@pytest.mark.parametrize("size", [8, 40])
def test_observation_size_independent_of_map(size):
    env = CoverageEnv(np.zeros((size, size), dtype=bool), batch_size=[2], obs_crop=11)
    obs = env.reset()["observation"]
    assert obs.shape == (2, 20, 11, 11) and obs.dtype == torch.uint8


# ---- the guide channel (obs_guide) ------------------------------------------------------------

def _corridor_env(batch):
    # 5x7: column 3 is a wall except its bottom cell, so the right half is reached only via (4, 3);
    # (1, 2) is an obstacle, which makes (0, 2) a dead end.
    grid = np.zeros((5, 7), dtype=bool)
    grid[:4, 3] = True
    grid[1, 2] = True
    return CoverageEnv(grid, batch_size=[batch], start=(0, 1), obs_crop=3, obs_scales=(1,), obs_global=False,
                       obs_guide=True)


def _know_all_but_right_half(env):
    """The robot knows the whole map; every cell left of the wall and the gap (4, 3) is visited."""
    env._known[:] = torch.where(env._obstacle, 2, 1).to(torch.int8)
    env._visited[:] = ~env._obstacle
    env._visited[:, :, 4:] = False


def test_guide_channel_name_and_position():
    names = observation_channels((1,), False, True)
    assert names == ["s1/free", "s1/obstacle", "s1/visited", "s1/base", "s1/frontier", "guide",
                     "battery", "step_fraction"]
    env = _corridor_env(1)
    td = env.reset()
    # After reset only the base (0,1) and, ahead (up), nothing (off the map) are known: the unknown
    # neighbours down (1,1), left (0,0) and right (0,2) are all targets at distance 1.
    assert env.guide_moves().tolist() == [[False, True, True, True]]
    assert _obs(env, td)["guide"] == [[0, 0, 0], [255, 0, 255], [0, 255, 0]]


@pytest.mark.parametrize("batch", [1, 3])
def test_guide_follows_the_shortest_known_path(batch):
    env = _corridor_env(batch)
    env.reset()
    _know_all_but_right_half(env)
    # From (0,1) the only way to the unvisited right half is down the left side to row 4, then
    # through (4,3): down is the one shortest first move (right leads into the dead end (0,2)).
    assert env.guide_moves().tolist() == [[False, True, False, False]] * batch
    # At (4,2) the next move is right, into the gap.
    env._pos[:] = torch.tensor([4, 2])
    assert env.guide_moves().tolist() == [[False, False, False, True]] * batch
    # From (2,2): down (3 cells to the gap); left is longer and up is the obstacle (1,2).
    env._pos[:] = torch.tensor([2, 2])
    assert env.guide_moves().tolist() == [[False, True, False, False]] * batch


def test_guide_is_empty_when_nothing_is_left_and_mixes_in_a_batch():
    env = _corridor_env(2)
    env.reset()
    _know_all_but_right_half(env)
    env._visited[1] = ~env._obstacle[1]  # robot 1 has covered everything
    assert env.guide_moves().tolist() == [[False, True, False, False], [False, False, False, False]]


def test_guide_never_reads_the_true_map():
    # An unknown cell is a target even if it is really an obstacle: the guide uses knowledge only.
    env = _corridor_env(1)
    env.reset()
    _know_all_but_right_half(env)
    env._known[0, 0, 2] = 0  # forget (0,2): unknown again, a target next to the robot
    assert env.guide_moves().tolist() == [[False, False, False, True]]


def test_guide_distance_and_shaping_reward_in_the_env():
    from permqn.common.config import RewardConfig

    grid = np.zeros((5, 7), dtype=bool)
    grid[:4, 3] = True
    grid[1, 2] = True
    env = CoverageEnv(grid, batch_size=[1], start=(0, 1), obs_crop=3, obs_scales=(1,), obs_global=False,
                      reward=RewardConfig(guide_shaping=0.5))
    td = env.reset()
    assert td["r_shaping"].item() == 0.0
    _know_all_but_right_half(env)
    moves, dist = env._guide()
    # (0,1) -> (1,1) (2,1) (3,1) (4,1) (4,2) (4,3) -> (4,4), the nearest unvisited cell: 7 moves.
    assert moves.tolist() == [[False, True, False, False]] and dist.tolist() == [7]
    env._gdist = dist
    td = env.step(td.set("action", torch.tensor([1])))["next"]  # down: one cell closer
    assert td["r_shaping"].item() == pytest.approx(0.5)
    td = env.step(td.set("action", torch.tensor([0])))["next"]  # back up: one cell further
    assert td["r_shaping"].item() == pytest.approx(-0.5)


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("views", [dict(obs_guide=True), dict(obs_scales=(1, 3), obs_global=False),
                                   dict(obs_guide=True, obs_home=True, dock=True, return_to_base=True)])
def test_small_batch_observation_is_the_batched_one(batch, views):
    """ObservationBuilder's plain-Python path for small CPU batches gives the batched path's bytes."""
    from permqn.common.maps import RandomMaps

    grids = RandomMaps(14, 17, 0.25).sample(batch, torch.Generator().manual_seed(5)).numpy()
    env = CoverageEnv(grids if batch > 1 else grids[0], batch_size=[batch], seed=1, obs_crop=7, **views)
    gen = torch.Generator().manual_seed(2)
    td = env.reset()
    assert env.world.small_batch and env.world.PYTHON_MAX_BATCH >= batch
    for _ in range(60):
        td = env.fast_step(torch.randint(0, env.missions.n_actions, (batch,), generator=gen), reward=False)
        home = env.home.fraction() if env.obs_home else None
        guide = env.guide_moves() if env.obs_guide else None
        small = env.views._observe_small(guide, None, home)
        assert torch.equal(small, env.views._observe_batched(guide, None, home))
        if guide is not None:
            assert torch.equal(small, td["observation"])
