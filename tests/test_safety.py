"""Tests for permqn.planners.safety: the safe-return shield over any policy, with and without recharge."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from permqn.planners import make_baseline
from permqn.planners.classical import RandomPolicy
from permqn.evaluation.episodes import run_episodes
from permqn.common.maps import RandomMaps
from permqn.world.missions import DOCK
from permqn.envs.coverage import CoverageEnv
from permqn.planners.safety import SafeReturn, must_return


def test_must_return_by_hand():
    e = torch.tensor([10.0, 9.0, 3.0, 1.0])
    d = torch.tensor([6, 6, -1, 0])
    # margin 2: 10 >= 6 + 4 is safe, 9 < 10 is not; no known path: left alone; home with 1 < 4.
    assert must_return(e, d, 2.0).tolist() == [False, True, False, True]
    assert must_return(e, d, 0.0).tolist() == [False, False, False, True]


class FiveActionRandom(RandomPolicy):
    """Uniform over all five actions (the dock included): the worst wrapped policy."""

    def forward(self, td):
        n = td.get("position").reshape(-1, 2).shape[0]
        td.set("action", torch.randint(0, 5, (n,), generator=self.generator).reshape(td.batch_size))
        return td


@pytest.mark.parametrize("recharge", [0, 2])
@pytest.mark.parametrize("five", [False, True])
def test_the_shield_never_strands_a_random_policy_on_random_maps(recharge, five):
    # Random maps of varied size and density, random bases, a budget too small to cover them.
    for seed in range(3):
        env = CoverageEnv(RandomMaps((8, 14), (8, 14), (0.0, 0.35)), batch_size=[8], budget_factor=0.6,
                          return_to_base=True, dock=True, recharge=recharge, seed=seed, include_known_map=True,
                          obs_crop=3, obs_scales=(1,), obs_global=False)
        inner = (FiveActionRandom if five else RandomPolicy)(env, seed=seed)
        metrics, _ = run_episodes(env, SafeReturn(inner, env))
        assert all(m["stranded"] == 0.0 for m in metrics)
        assert all(m["returned"] == 1.0 for m in metrics)
        if not five:  # (a random docker may end its episode at the base by itself)
            assert all(m["shielded"] == 1.0 for m in metrics)  # the random walk alone would strand
            if recharge:
                assert all(m["charges"] == recharge for m in metrics)


def test_without_the_shield_a_random_policy_is_stranded():
    # The same setting without the shield: the test above is not vacuous.
    env = CoverageEnv(RandomMaps(12, 12, 0.2), batch_size=[8], budget_factor=0.6, return_to_base=True,
                      dock=True, seed=0, include_known_map=True, obs_crop=3, obs_scales=(1,), obs_global=False)
    metrics, _ = run_episodes(env, RandomPolicy(env, seed=0))
    assert sum(m["stranded"] for m in metrics) >= 4


def test_the_shield_docks_at_home_and_resumes_after_a_charge():
    # A 1 x 12 corridor, budget 8, two charges: frontier walks right, the shield turns it home at
    # E < d + 4, docks, and after the charge frontier goes on from where it was.
    env = CoverageEnv(np.zeros((1, 12), bool), start=(0, 0), energy_budget=8, recharge=2,
                      include_known_map=True)
    policy = SafeReturn(make_baseline("frontier", env), env)
    td = env.reset()
    trace = []
    while True:
        td = policy(td)
        trace.append((int(td["position"][1]), int(td["action"]), bool(td["shield"])))
        td = env.step(td)["next"]
        if td["done"].all():
            break
    actions = [a for _, a, _ in trace]
    # Battery 1: three moves right (E = 5, d = 3: 5 < 3 + 2 + 2 -> home), three back, dock (E = 2).
    assert actions[:7] == [3, 3, 3, 2, 2, 2, DOCK]
    assert [s for _, _, s in trace[:7]] == [False] * 3 + [True] * 4
    # After the charge (the docking step) frontier resumes at the base with a full battery.
    assert trace[7] == (0, 3, False)
    assert td["stranded"].item() is False and td["at_base"].item() and int(td["charges"]) == 2
    assert policy.takeovers[0] == 3 and policy.steps[0] == sum(s for _, _, s in trace)


@pytest.mark.parametrize("name", ["frontier", "boustrophedon"])
def test_shielded_baselines_cover_a_map_over_charges(name):
    env = CoverageEnv(RandomMaps(10, 10, 0.15), batch_size=[3], budget_factor=0.5, recharge=20,
                      seed=1, include_known_map=True, obs_crop=3, obs_scales=(1,), obs_global=False)
    metrics, _ = run_episodes(env, SafeReturn(make_baseline(name, env), env))
    for m in metrics:
        assert (m["coverage"], m["success"], m["stranded"]) == (1.0, 1.0, 0.0)
        assert 1 <= m["charges"] <= 20


def test_the_shield_leaves_a_safe_policy_alone():
    env = CoverageEnv(np.zeros((4, 4), bool), batch_size=[2], start=(0, 0), energy_budget=100,
                      return_to_base=True, dock=True, include_known_map=True)
    inner = make_baseline("frontier", env)
    metrics, _ = run_episodes(env, SafeReturn(inner, env))
    assert all((m["shielded"], m["shield_steps"], m["success"]) == (0.0, 0.0, 1.0) for m in metrics)


# ----------------------------------------------------------------------------------------------
# eval.py and the config
# ----------------------------------------------------------------------------------------------


def test_eval_cli_recharge_with_the_shield_writes_the_mission_metrics(tmp_path):
    import json

    from permqn.cli import eval as eval_cli

    out = tmp_path / "out.json"
    eval_cli.main(["--policy", "boustrophedon", "--safe-return", "--recharge", "5", "--charge-steps", "2",
                   "--budget-factor", "0.5", "--dynamic-obstacles", "0", "--random", "10", "10", "0.1", "2",
                   "--episodes", "2", "--seed", "0", "--json", str(out)])
    data = json.loads(out.read_text())
    assert data["recharge"] == 5 and data["return_to_base"] and data["safe_return"]
    for row in data["per_map"]:
        assert row["stranded"] == 0.0 and row["returned"] == 1.0 and row["charges"] >= 1
        assert {"coverage_per_charge", "shielded", "shield_steps"} <= set(row)
    assert data["aggregate"]["stranded"] == 0.0


@pytest.mark.parametrize("flag, value", [("--recharge", "-1"), ("--charge-steps", "0"), ("--dynamic-obstacles", "-2")])
def test_eval_cli_rejects_bad_mission_flags(flag, value, tmp_path):
    from permqn.cli import eval as eval_cli
    from permqn.common.errors import InputError

    with pytest.raises(InputError, match=flag):
        eval_cli.main(["--policy", "frontier", "--random", "8", "8", "0.1", "1", flag, value,
                       "--json", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()


def test_env_config_checks_the_mission_keys():
    from permqn.common.config import load_config
    from permqn.common.errors import InputError

    cfg = load_config(data={"env": {"recharge": 3, "charge_steps": 4, "dock": True, "obs_home": True}}).env
    assert (cfg.recharge, cfg.charge_steps, cfg.dock, cfg.obs_home) == (3, 4, True, True)
    with pytest.raises(InputError, match="charge_steps"):
        load_config(data={"env": {"charge_steps": 0}})
    with pytest.raises(InputError, match="recharge"):
        load_config(overrides=["env.recharge=-1"])
