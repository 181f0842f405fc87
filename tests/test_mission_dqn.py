"""The mission DQN: budget ranges, the mission channels and reward terms, and a
tiny ``configs/dqn-mission.yaml`` run end to end (5 actions, eval.py with ``--return-to-base``)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import run_script

from permqn.cli import eval as eval_cli
from permqn.cli import train
from permqn.world import missions
from permqn.common.checkpoint import read_checkpoint
from permqn.common.config import RewardConfig, load_config
from permqn.envs.coverage import CoverageEnv, make_env
from permqn.common.errors import InputError
from permqn.common.maps import RandomMaps
from permqn.paper.rewards import reward_terms

# module-scoped fixtures: the whole file runs in one xdist worker (make test: pytest -n 2 --dist loadgroup)
pytestmark = pytest.mark.xdist_group("test_mission_dqn")

ROOT = Path(__file__).resolve().parents[1]


def _factors(env):
    return (env.world.budget / env.world.n_free.float()).tolist()


def test_budget_range_is_drawn_per_episode_seeded_and_in_range():
    maps = RandomMaps((8, 16), (8, 16), (0.0, 0.2))
    a = CoverageEnv(maps, batch_size=(32,), budget_factor=(0.5, 3.0), seed=3)
    a.reset()
    fa = _factors(a)
    assert all(0.5 - 1e-5 <= f <= 3.0 + 1e-5 for f in fa)
    assert max(fa) - min(fa) > 1.0  # drawn per robot, not one factor for all
    b = CoverageEnv(maps, batch_size=(32,), budget_factor=(0.5, 3.0), seed=3)
    b.reset()
    assert _factors(b) == fa  # seeded
    c = CoverageEnv(maps, batch_size=(32,), budget_factor=(0.5, 3.0), seed=4)
    c.reset()
    assert _factors(c) != fa
    # a new episode draws again
    td = a.reset()
    a._reset(td.set("_reset", torch.ones(32, 1, dtype=torch.bool)))
    assert _factors(a) != fa


def test_scalar_budget_is_unchanged_by_the_range_option():
    maps = RandomMaps((8, 16), (8, 16), (0.0, 0.2))
    a = CoverageEnv(maps, batch_size=(8,), budget_factor=1.5, seed=1)
    b = CoverageEnv(maps, batch_size=(8,), budget_factor=[1.5, 1.5], seed=1)
    ta, tb = a.reset(), b.reset()
    assert torch.equal(a.world.budget, 1.5 * a.world.n_free.float())
    assert torch.equal(ta["base"], tb["base"])  # the draw comes after the bases


def test_config_budget_range_reaches_the_env():
    cfg = load_config(ROOT / "configs/dqn-mission.yaml", ["env.batch_size=8", "env.random_height=[8, 12]",
                                                           "env.random_width=[8, 12]"])
    env = make_env(cfg.env, cfg.reward, seed=0)
    env.reset()
    assert all(0.5 - 1e-5 <= f <= 3.0 + 1e-5 for f in _factors(env))
    assert env.action_spec.n == 5 and env.channel_names[-2:] == ["home_guide", "home_spare"]


@pytest.mark.slow
@pytest.mark.parametrize("value", ["[2, 1]", "[0, 1]", "[1, 2, 3]"])
def test_bad_budget_range_is_a_one_line_error_exit_2(value, tmp_path):
    rc, _, stderr = run_script("permqn.cli.train", ["--config", str(ROOT / "configs/dqn-mission.yaml"),
                                                    "--run-dir", str(tmp_path / "r"), f"env.budget_factor={value}"])
    assert rc == 2
    assert stderr.strip().count("\n") == 0 and "env.budget_factor" in stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("spare_steps", [missions.HOME_SPARE_SCALE, 16.0])
def test_home_guide_and_spare_planes(spare_steps):
    grid = np.zeros((5, 9), dtype=bool)
    env = CoverageEnv(grid, batch_size=(1,), start=(2, 0), energy_budget=30.0, return_to_base=True, dock=True,
                      obs_home_guide=True, obs_crop=5, obs_scales=(1,), obs_global=False,
                      home_spare_steps=spare_steps)
    td = env.reset()
    for _ in range(3):  # right, three times: the way home is left
        td = env.fast_step(torch.tensor([3]))
    obs = td["observation"][0]
    g, sp = env.channel_names.index("home_guide"), env.channel_names.index("home_spare")
    h = 2
    assert obs[g, h, h - 1] == 255 and int(obs[g].sum()) == 255  # only "left" leads home
    d, e = int(td["home_distance"]), float(td["energy"])
    assert d == 3 and e == 27.0
    assert int(obs[sp, 0, 0]) == round(255 * min(1.0, (e - d - missions.HOME_MARGIN) / spare_steps))
    assert bool(env.home.moves()[0, 2]) and int(env.home.moves().sum()) == 1


def test_mission_reward_terms():
    cfg = RewardConfig(stranded_penalty=5.0, dock_bonus=2.0, home_shaping=1.0, revisit_penalty=0, bump_penalty=0,
                       energy_aware=False, constant_weights=[0.0, 0.0, 0.0])
    z = torch.zeros(3, dtype=torch.bool)
    common = dict(new_cell=z, revisit=z, bump=z, step_count=torch.ones(3), path_length=torch.ones(3),
                  p_battery=torch.full((3,), 0.5), p_battery_prev=torch.tensor([0.5, 0.25, 1.0]),
                  full_coverage=z, at_base=z, battery_empty=z)
    out = reward_terms(cfg, **common, stranded=torch.tensor([True, False, False]),
                       dock_home=torch.tensor([False, True, True]),
                       home_deficit_prev=torch.tensor([0.0, 0.0, 3.0]), home_deficit=torch.tensor([2.0, 0.0, 3.0]))
    assert out["r_terminal"].tolist() == [-5.0, 1.5, 0.0]  # a dock with a full battery pays nothing
    assert out["r_shaping"].tolist() == [-2.0, 0.0, 0.0]
    assert missions.home_deficit(torch.tensor([5.0, 1.0, 9.0]), torch.tensor([4, -1, 3])).tolist() == [1.0, 0.0, 0.0]
    # defaults: no mission term
    base = reward_terms(RewardConfig(), **common)
    again = reward_terms(RewardConfig(), **common, stranded=torch.ones(3, dtype=torch.bool),
                         dock_home=torch.ones(3, dtype=torch.bool), home_deficit_prev=torch.zeros(3),
                         home_deficit=torch.ones(3))
    assert torch.equal(base["reward"], again["reward"])


TINY = [
    "env.random_height=[6, 9]", "env.random_width=[6, 9]", "env.batch_size=4", "env.budget_factor=[0.8, 2.0]",
    "dqn.channels=[8, 16]", "dqn.hidden=32", "dqn.frames_per_batch=64", "dqn.warmup_frames=64",
    "dqn.replay_ratio=0", "dqn.updates_per_batch=2", "dqn.eps_frames=256", "dqn.eval_random=[[7, 7, 0.1, 1]]",
    "dqn.eval_missions=[[1.0, 0], [0.5, 3]]", "dqn.init_from=null",
    "replay.capacity=2000", "replay.batch_size=16", "train.total_frames=256", "train.eval_every=128",
    "train.eval_episodes=1", "train.checkpoint_every=0", "logging.progress=false", "logging.tensorboard=false",
]


@pytest.fixture(scope="module")
def mission_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("mission") / "run"
    train.main(["--config", str(ROOT / "configs/dqn-mission.yaml"), "--run-dir", str(run_dir), *TINY])
    return run_dir


def test_home_closer_plane_marks_a_step_towards_home():
    grid = np.zeros((5, 9), dtype=bool)
    env = CoverageEnv(grid, batch_size=(1,), start=(2, 0), energy_budget=30.0, return_to_base=True, dock=True,
                      obs_home_guide=True, obs_home_closer=True, obs_crop=5, obs_scales=(1,), obs_global=False)
    td = env.reset()
    c = env.channel_names.index("home_closer")
    assert env.channel_names[-3:] == ["home_guide", "home_spare", "home_closer"]
    seen = [int(td["observation"][0, c, 0, 0])]
    for a in (3, 3, 2, 2, 0, 1, 3):  # right, right (away), left, left (home), up (away), down (home), right
        td = env.fast_step(torch.tensor([a]))
        assert int(td["observation"][0, c].min()) == int(td["observation"][0, c].max())  # a constant plane
        seen.append(int(td["observation"][0, c, 0, 0]))
    assert seen == [0, 0, 0, 255, 255, 0, 255, 0]
    td = env.reset()
    assert int(td["observation"][0, c, 0, 0]) == 0
    with pytest.raises(ValueError, match="obs_home_closer: needs obs_home_guide"):
        CoverageEnv(grid, batch_size=(1,), obs_home_closer=True)


def test_home_closer_without_home_guide_is_a_config_error():
    with pytest.raises(InputError, match="env.obs_home_closer: needs env.obs_home_guide"):
        load_config(ROOT / "configs/dqn-mission.yaml", ["env.obs_home_guide=false", "env.obs_home_closer=true"])


def test_home_spare_steps_is_stored_only_when_not_the_default(tmp_path):
    from permqn.learners import checkpoint_policy, dqn, imitation
    from permqn.learners.dqn import env_obs_kwargs
    from permqn.common.config import EnvConfig

    assert EnvConfig().home_spare_steps == missions.HOME_SPARE_SCALE  # one default
    cfg = load_config(ROOT / "configs/dqn-mission.yaml")
    assert "home_spare_steps" not in env_obs_kwargs(cfg)  # older checkpoints: the plane they were trained on
    cfg.env.home_spare_steps = 16.0
    cfg.env.obs_home_closer = True
    assert env_obs_kwargs(cfg)["home_spare_steps"] == 16.0 and env_obs_kwargs(cfg)["obs_home_closer"]
    # a checkpoint with both builds its env with both
    cfg.env.batch_size, cfg.env.random_height, cfg.env.random_width = 2, [8, 8], [8, 8]
    env = make_env(cfg.env, cfg.reward, seed=0)
    path = tmp_path / "m.pt"
    imitation.save_student(path, cfg, dqn.make_qnet(cfg, env.n_channels), env, history=[])
    env_kwargs, make = checkpoint_policy(path)
    assert env_kwargs["home_spare_steps"] == 16.0 and env_kwargs["obs_home_closer"] is True
    own = CoverageEnv(np.zeros((8, 8), dtype=bool), batch_size=(2,), seed=0, **env_kwargs)
    assert own.home_spare_steps == 16.0 and own.channel_names[-1] == "home_closer"
    assert make(own)(own.reset())["action"].shape == (2,)


@pytest.mark.slow
def test_home_spare_steps_out_of_range_is_a_one_line_error(tmp_path):
    rc, _, stderr = run_script("permqn.cli.train", ["--config", "configs/dqn-mission.yaml", "--run-dir",
                                                    str(tmp_path / "r"), "env.home_spare_steps=0"])
    assert rc == 2
    assert stderr.strip().count("\n") == 0 and "env.home_spare_steps" in stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_mission_checkpoint_has_five_actions_and_mission_options(mission_run):
    ckpt = read_checkpoint(mission_run / "checkpoint.pt")
    assert ckpt["qnet"]["head.3.weight"].shape[0] == 5  # up, down, left, right, dock
    assert ckpt["env_kwargs"]["dock"] and ckpt["env_kwargs"]["obs_home"] and ckpt["env_kwargs"]["obs_home_guide"]
    assert ckpt["channel_names"][-2:] == ["home_guide", "home_spare"]
    metrics = json.loads((mission_run / "metrics.json").read_text())
    maps = [r["map"] for r in metrics["per_map"]]
    assert any(m.startswith("rtb1/") for m in maps) and any(m.startswith("recharge0.5/") for m in maps)
    assert "stranded" in metrics["aggregate"]


@pytest.mark.slow
def test_eval_cli_on_the_mission_checkpoint(mission_run, tmp_path):
    out = tmp_path / "out.json"
    grid = tmp_path / "m.npy"
    np.save(grid, np.zeros((6, 6), dtype=bool))
    eval_cli.main(["--policy", str(mission_run / "checkpoint.pt"), "--maps", str(grid), "--return-to-base",
                   "--budget-factor", "1.0", "--episodes", "2", "--json", str(out)])
    agg = json.loads(out.read_text())["aggregate"]
    for key in ("returned", "stranded", "charges", "coverage_per_charge", "coverage", "steps"):
        assert agg.get(key) is not None, key
    # without a mission flag the checkpoint's dock action (5 actions) is kept
    eval_cli.main(["--policy", str(mission_run / "checkpoint.pt"), "--maps", str(grid), "--json", str(out)])
    # with the shield: the shield's counts are reported
    eval_cli.main(["--policy", str(mission_run / "checkpoint.pt"), "--maps", str(grid), "--recharge", "3",
                   "--budget-factor", "0.5", "--safe-return", "--json", str(out)])
    agg = json.loads(out.read_text())["aggregate"]
    assert agg["stranded"] == 0 and "shield_steps" in agg


def test_init_from_copies_by_channel_and_action():
    from permqn.learners.dqn import build_learner, init_from_checkpoint

    cfg = load_config(ROOT / "configs/dqn-mission.yaml", ["env.batch_size=2", "env.random_height=[8, 8]",
                                                           "env.random_width=[8, 8]"])
    env = make_env(cfg.env, cfg.reward, seed=0)
    learner = build_learner(cfg, env)
    done = init_from_checkpoint(learner.qnet, ROOT / "permqn/data/models/cnn-dqn.pt", env.channel_names)
    assert "features.0.weight" in done["partial"] and "head.3.weight" in done["partial"]
    src = read_checkpoint(ROOT / "permqn/data/models/cnn-dqn.pt")
    names = list(src["channel_names"])
    w = learner.qnet.features[0].weight
    for j, name in enumerate(env.channel_names):
        want = src["qnet"]["features.0.weight"][:, names.index(name)] if name in names else torch.zeros_like(w[:, j])
        assert torch.equal(w[:, j].detach(), want), name
    assert torch.equal(learner.qnet.head[3].weight[:4].detach(), src["qnet"]["head.3.weight"])


def test_ignored_channel_does_not_change_the_values():
    from permqn.learners.dqn import make_qnet

    cfg = load_config(ROOT / "configs/dqn-mission.yaml", ["dqn.ignore_channels=[step_fraction]", "env.batch_size=2",
                                                           "env.random_height=[8, 8]", "env.random_width=[8, 8]"])
    env = make_env(cfg.env, cfg.reward, seed=0)
    net = make_qnet(cfg, env.n_channels, 5, env.channel_names)
    obs = env.reset()["observation"].clone()
    j = env.channel_names.index("step_fraction")
    q = net(obs)
    obs[:, j] = 200
    assert torch.equal(net(obs), q)
    obs[:, env.channel_names.index("home_spare")] = 0
    assert not torch.equal(net(obs), q)
    from permqn.common.errors import InputError

    with pytest.raises(InputError, match="dqn.ignore_channels"):
        make_qnet(load_config(ROOT / "configs/dqn-mission.yaml", ["dqn.ignore_channels=[nope]"]), env.n_channels, 5,
                  env.channel_names)


def test_four_action_checkpoint_runs_in_a_dock_env(tmp_path):
    out, grid = tmp_path / "out.json", tmp_path / "m.npy"
    np.save(grid, np.zeros((6, 6), dtype=bool))
    eval_cli.main(["--policy", str(ROOT / "permqn/data/models/cnn-dqn.pt"), "--maps", str(grid), "--return-to-base",
                   "--budget-factor", "1.0", "--json", str(out)])
    assert json.loads(out.read_text())["aggregate"]["charges"] == 0  # it never docks (4 outputs)


@pytest.mark.slow
def test_stage2_config_mixes_recharge_episodes_and_evaluates_full_missions(tmp_path):
    # docs/research/configs/dqn-mission2.yaml: warm start from cnn-mission.pt, 30 % of the training episodes may
    # charge (env.recharge_fraction); the held-out evaluation runs each mission whole (fraction 1).
    cfg = load_config(ROOT / "docs/research/configs/dqn-mission2.yaml", ["env.batch_size=64", "env.random_height=[8, 12]",
                                                            "env.random_width=[8, 12]"])
    assert cfg.env.recharge == 20 and cfg.env.recharge_fraction == 0.3
    env = make_env(cfg.env, cfg.reward, seed=0)
    env.reset()
    limits = env.world.max_charges
    assert set(limits.tolist()) == {0, 20} and 5 < int((limits > 0).sum()) < 35
    run_dir = tmp_path / "run"
    tiny = [t for t in TINY if not t.startswith("dqn.channels") and not t.startswith("dqn.hidden")
            and t != "dqn.init_from=null"]
    train.main(["--config", str(ROOT / "docs/research/configs/dqn-mission2.yaml"), "--run-dir", str(run_dir), *tiny])
    out = tmp_path / "heldout.json"
    import importlib.util

    spec = importlib.util.spec_from_file_location("mission_heldout", ROOT / "scripts/mission_heldout.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    script.main([str(run_dir / "checkpoint.pt"), str(ROOT / "permqn/data/models/cnn-mission.pt"), "--config",
                 str(ROOT / "docs/research/configs/dqn-mission2.yaml"), "--random", "7", "7", "0.1", "1", "--json", str(out)])
    res = json.loads(out.read_text())
    assert [set(r["missions"]) for r in res] == [{"rtb1", "recharge0.5"}] * 2
    assert res[1]["per_map"][0]["map"] == res[0]["per_map"][0]["map"]  # the same maps for both
