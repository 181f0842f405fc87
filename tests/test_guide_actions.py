"""The network choosing among the guide's moves only (dqn.guide_actions)."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from permqn.learners.dqn import MASK_PENALTY, ActionMask, QNetwork, guide_moves_of, off_guide
from permqn.common.config import load_config
from permqn.common.errors import InputError
from permqn.envs.coverage import CoverageEnv, observation_channels

NAMES = observation_channels((1,), False, True)
GUIDE = NAMES.index("guide")


def _corridor_env(batch: int = 1):
    """A 3 x 5 map, base (1, 0): the only unknown cells lie to the right, so only "right" is a guide move
    once the neighbours up and down are known obstacles."""
    grid = np.ones((3, 5), dtype=bool)
    grid[1, :] = False
    return CoverageEnv(grid, batch_size=[batch], start=(1, 0), obs_crop=5, obs_scales=(1,), obs_global=False,
                       obs_guide=True)


def _sensed(env):
    """Step into the walls above and below the base, so the guide leaves only one move."""
    td = env.reset()
    for a in (0, 1):
        td["action"] = torch.full((env.B,), a)
        td = env.step(td)["next"]
    return td


@pytest.mark.parametrize("batch", [1, 3])
def test_off_guide_marks_every_move_but_the_guides(batch):
    td = _sensed(_corridor_env(batch))
    g = guide_moves_of(td["observation"], GUIDE)
    assert g.tolist() == [[False, False, False, True]] * batch  # right only: the rest is known
    assert off_guide(td["observation"], GUIDE).tolist() == [[True, True, True, False]] * batch
    # a fifth action (dock) is never ruled out by the guide
    assert off_guide(td["observation"], GUIDE, 5)[0].tolist() == [True, True, True, False, False]


def test_off_guide_rules_out_nothing_when_nothing_is_left():
    obs = torch.zeros(2, len(NAMES), 5, 5, dtype=torch.uint8)
    obs[1, GUIDE, 1, 2] = 255  # the move up
    assert off_guide(obs, GUIDE).tolist() == [[False] * 4, [False, True, True, True]]


def test_network_and_exploration_mask_follow_the_guide():
    td = _sensed(_corridor_env())
    torch.manual_seed(0)
    net = QNetwork(len(NAMES), 5, channels=[8], hidden=16, guide_mask_channel=GUIDE)
    ref = QNetwork(len(NAMES), 5, channels=[8], hidden=16)
    ref.load_state_dict(net.state_dict())
    diff = ref(td["observation"]) - net(td["observation"])
    assert diff[0].tolist() == pytest.approx([MASK_PENALTY, MASK_PENALTY, MASK_PENALTY, 0.0])
    assert int(net(td["observation"]).argmax(-1)) == 3
    am = ActionMask(None, guide_channel=GUIDE)(TensorDict({"observation": td["observation"]}, batch_size=[1]))
    assert am["action_mask"].tolist() == [[False, False, False, True]]


def test_guide_actions_needs_the_guide_channel(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("mode: dqn\nenv:\n  obs_guide: false\ndqn:\n  guide_actions: true\n")
    with pytest.raises(InputError, match="dqn.guide_actions"):
        load_config(path)


def test_guided_config_loads():
    cfg = load_config("configs/dqn-guided.yaml")
    assert cfg.dqn.guide_actions and cfg.env.obs_guide and not cfg.memory.enabled and cfg.dqn.eval_epsilon == 0


@pytest.mark.slow
def test_shipped_guided_model_covers_a_real_map_without_breaker():
    """permqn/data/models/cnn-guided.pt: guide actions on, no loop breaker, no memory; full coverage."""
    from pathlib import Path

    from permqn.common.checkpoint import read_checkpoint
    from permqn.learners import checkpoint_policy
    from permqn.evaluation.episodes import evaluate_maps

    path = Path(__file__).resolve().parents[1] / "permqn" / "data" / "models" / "cnn-guided.pt"
    cfg = read_checkpoint(path)["config"]
    assert cfg["dqn"]["guide_actions"] and cfg["dqn"]["eval_epsilon"] == 0 and not cfg["memory"]["enabled"]
    env_kwargs, make_policy = checkpoint_policy(path)
    mp = Path(__file__).resolve().parents[1] / "permqn" / "data" / "maps" / "random-32-32-20.map"
    res, _ = evaluate_maps(make_policy, [mp], episodes=2, seed=0, env_kwargs=env_kwargs)
    assert res["per_map"][0]["coverage"] == 1.0


def test_off_guide_with_home_guide_allows_the_way_home_too():
    """A mission model (dqn.guide_actions with env.obs_home_guide): the guide's moves and the moves of
    a shortest known path home are allowed, nothing else; the dock is never ruled out by them."""
    home = len(NAMES)  # a home_guide channel after the others, as the env appends it
    obs = torch.zeros(2, len(NAMES) + 1, 5, 5, dtype=torch.uint8)
    obs[:, GUIDE, 1, 2] = 255  # the guide: up
    obs[0, home, 2, 1] = 255  # the way home: left (robot 0); robot 1 is at its base (no home move)
    assert off_guide(obs, GUIDE, 4, home).tolist() == [[False, True, False, True], [False, True, True, True]]
    assert off_guide(obs, GUIDE, 5, home)[0].tolist() == [False, True, False, True, False]
    obs[1, GUIDE] = 0
    obs[1, home, 3, 2] = 255  # everything covered: only the way home (down) is left
    assert off_guide(obs, GUIDE, 4, home)[1].tolist() == [True, False, True, True]


def test_mission_guided_config_allows_the_home_guide_channel():
    from permqn.learners.dqn import home_guide_action_channel, make_qnet
    from permqn.envs.coverage import make_env

    cfg = load_config("configs/dqn-mission-guided.yaml", ["env.batch_size=2"])
    env = make_env(cfg.env, cfg.reward, seed=0)
    ch = home_guide_action_channel(cfg)
    assert ch == env.channel_names.index("home_guide")
    qnet = make_qnet(cfg, env.n_channels, env.missions.n_actions, env.channel_names)
    assert qnet.home_guide_channel == ch and qnet.n_actions == 5
    assert home_guide_action_channel(load_config("configs/dqn-guided.yaml")) is None


@pytest.mark.slow
@pytest.mark.parametrize("mission", [dict(return_to_base=True, budget_factor=1.0),
                                     dict(return_to_base=True, budget_factor=0.5, recharge=20)])
def test_shipped_mission_model_comes_home_by_itself(mission):
    """permqn/data/models/cnn-mission-guided.pt alone (no shield, no breaker): back at the base and never
    stranded on a real map, with return_to_base at 1.0 x n_free and with recharge at 0.5."""
    from pathlib import Path

    from permqn.learners import checkpoint_policy
    from permqn.evaluation.episodes import evaluate_maps

    root = Path(__file__).resolve().parents[1]
    env_kwargs, make_policy = checkpoint_policy(root / "permqn" / "data" / "models" / "cnn-mission-guided.pt")
    assert env_kwargs["dock"] and env_kwargs["obs_home_guide"]
    recharge = mission.pop("recharge", 0)
    env_kwargs.update(recharge=recharge)
    res, _ = evaluate_maps(make_policy, [root / "permqn" / "data" / "maps" / "random-32-32-10.map"], episodes=2,
                           seed=0, env_kwargs=env_kwargs, **mission)
    row = res["per_map"][0]
    assert row["returned"] == 1.0 and row["stranded"] == 0.0
    assert row["coverage"] == 1.0 if recharge else row["coverage"] > 0.8


@pytest.mark.slow
def test_shipped_mission_model_is_an_ensemble_and_the_shield_check_runs():
    """The shipped mission model is the ensemble of three seeds; scripts/mission_shield_check.py
    counts its shield states and off-home moves on generated maps (never more off-home moves than
    shield states, one JSON line per checkpoint)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from permqn.common.checkpoint import read_checkpoint

    root = Path(__file__).resolve().parents[1]
    ckpt = read_checkpoint(root / "permqn" / "data" / "models" / "cnn-mission-guided.pt")
    assert ckpt["ensemble"] == 3 and [m["seed"] for m in ckpt["members"]] == [0, 1, 2]
    proc = subprocess.run([sys.executable, "scripts/mission_shield_check.py", "permqn/data/models/cnn-mission-guided.pt",
                           "--random", "16", "0.1", "2", "--seed", "5"], capture_output=True, text=True, cwd=root,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    row = json.loads(proc.stdout.strip())
    assert row["episodes"] == 2 and 0 <= row["off_home"] <= row["shield_states"] and row["stranded"] == 0
    assert row["shield_states"] > 0  # at half a battery per charge the teacher heads home on 16 x 16
