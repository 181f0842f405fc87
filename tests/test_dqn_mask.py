"""Known-obstacle masking of the Q-network (dqn.mask_known_obstacles)."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from permqn.learners.dqn import MASK_PENALTY, ActionMask, QNetwork, blocked_moves
from permqn.envs.coverage import CoverageEnv, observation_channels


def _env():
    grid = np.zeros((4, 4), dtype=bool)
    grid[1, 2] = True  # obstacle right of the base (1, 1)
    return CoverageEnv(grid, batch_size=[1], start=(1, 1), obs_crop=5, obs_scales=(1,), obs_global=False)


def test_blocked_moves_reads_known_obstacles_and_map_edge():
    env = _env()
    td = env.reset()
    ch = observation_channels((1,), False).index("s1/obstacle")
    # nothing known yet: only the map is unknown around (1, 1); no neighbour is off the map
    assert blocked_moves(td["observation"], ch).tolist() == [[False, False, False, False]]
    td["action"] = torch.tensor([3])  # bump into (1, 2): now a known obstacle
    td = env.step(td)["next"]
    assert blocked_moves(td["observation"], ch).tolist() == [[False, False, False, True]]
    td["action"] = torch.tensor([0])  # up to (0, 1): the row above is off the map
    td = env.step(td)["next"]
    assert blocked_moves(td["observation"], ch).tolist() == [[True, False, False, False]]


@pytest.mark.parametrize("mask", [True, False])
def test_masked_network_lowers_blocked_actions_only(mask):
    env = _env()
    td = env.reset()
    td["action"] = torch.tensor([3])
    td = env.step(td)["next"]
    ch = observation_channels((1,), False).index("s1/obstacle")
    torch.manual_seed(0)
    net = QNetwork(env.n_channels, 5, channels=[8], hidden=16, mask_channel=ch if mask else None)
    ref = QNetwork(env.n_channels, 5, channels=[8], hidden=16)
    ref.load_state_dict(net.state_dict())
    diff = ref(td["observation"]) - net(td["observation"])
    expected = [0.0, 0.0, 0.0, MASK_PENALTY if mask else 0.0]
    assert diff[0].tolist() == pytest.approx(expected)
    am = ActionMask(ch)(TensorDict({"observation": td["observation"]}, batch_size=[1]))
    assert am["action_mask"].tolist() == [[True, True, True, False]]
