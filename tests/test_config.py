"""Every config field is checked for type and range when the config is loaded, and train.py stops
with a one-line error naming the key before it writes anything (docs/spec.md#command-line)."""

import dataclasses
import sys
import typing
from pathlib import Path

import pytest

from conftest import run_script
import yaml

from permqn.common import config as C
from permqn.common.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from permqn.cli import train  # noqa: E402

#: An out-of-range value (as an override's YAML text) for every field whose type leaves room for
#: one; fields of type bool have none.
OUT_OF_RANGE = {
    "name": "'a/b'", "seed": "-1", "device": "gpu", "mode": "neural",
    "env.map": "''", "env.random_height": "1", "env.random_width": "[8, 4]", "env.obstacle_density": "1.0",
    "env.batch_size": "-1", "env.start": "[1]", "env.budget_factor": "0", "env.energy_budget": "-5",
    "env.sensor_range": "0", "env.max_steps": "0", "env.high_cost_density": "1.0", "env.high_cost": "0",
    "env.dynamic_obstacles": "-1", "env.state_encoding": "grid", "env.map_style": "hexagons", "env.obs_crop": "4", "env.obs_scales": "[0]",
    "env.cell_size": "0", "env.memory_limit_gb": "-1", "env.recharge": "-1", "env.charge_steps": "0",
    "env.recharge_fraction": "1.5", "env.home_spare_steps": "0",
    "reward.coverage_modulation": "sine", "reward.decay_factor": "0", "reward.period": "0",
    "reward.path_length_mode": "total", "reward.path_sign": ".inf", "reward.path_k": "0",
    "reward.energy_mode": "both", "reward.a1": "-1", "reward.b1": "-1", "reward.c2": "-1",
    "reward.energy_k": "0", "reward.n": "1.0", "reward.k1": "-1", "reward.k2": "-1",
    "reward.weight_gamma": "-1", "reward.weight_epsilon": "-1", "reward.eta1": "-1", "reward.eta2": "-1",
    "reward.eta3": "-1", "reward.constant_weights": "[1, 2]", "reward.revisit_penalty": "-1",
    "reward.bump_penalty": "-1", "reward.guide_shaping": "-1", "reward.coverage_bonus": "-1",
    "reward.return_bonus": "-1", "reward.empty_battery_penalty": "-1",
    "reward.stranded_penalty": "-1", "reward.dock_bonus": "-1", "reward.home_shaping": "-1",
    "replay.capacity": "0", "replay.n_step": "0", "replay.gamma": "1.5", "replay.time_decay": "0",
    "replay.epsilon": "0", "replay.batch_size": "0", "replay.update_weight": "raw", "replay.replay_every": "0",
    "replay.sampler": "fifo", "replay.td_error_mix": "-1",
    "memory.capacity": "0", "memory.mu": "[0.5, 0.5, 0.5]", "memory.retrieve_k": "0", "memory.window": "0",
    "memory.repeat_limit": "0", "memory.replace": "random",
    "tabular.state": "cell", "tabular.battery_bins": "-1", "tabular.frontier_dist": "0", "tabular.robots": "0",
    "tabular.alpha": "0", "tabular.gamma": "1.5", "tabular.epsilon_start": "1.5", "tabular.epsilon_end": "-0.1",
    "tabular.epsilon_decay": "0", "tabular.q_init": ".nan", "tabular.recall_match": "best",
    "tabular.eval_stuck": "-1", "tabular.distance_shaping": "-1", "tabular.loop_guard": "-.inf",
    "dqn.channels": "[]", "dqn.hidden": "0", "dqn.lr": "0", "dqn.gamma": "2", "dqn.loss": "l1",
    "dqn.target_update": "never", "dqn.tau": "0", "dqn.target_update_interval": "0", "dqn.grad_clip": "0",
    "dqn.eps_start": "1.5", "dqn.eps_end": "-1", "dqn.eps_frames": "0", "dqn.frames_per_batch": "0",
    "dqn.updates_per_batch": "0", "dqn.warmup_frames": "-1", "dqn.eval_random": "[[24, 24, 0.1, 0]]",
    "dqn.eval_epsilon": "2", "dqn.eval_breaker": "stop", "dqn.threads": "-1",
    "dqn.replay_ratio": "-0.5", "dqn.n_step": "0",
    "dqn.eval_missions": "[[0, 0]]", "dqn.init_from": "''", "dqn.lr_end": "-0.1", "dqn.ignore_channels": "[1]",
    "train.episodes": "0", "train.total_frames": "0", "train.eval_every": "-1", "train.eval_episodes": "0",
    "train.eval_maps": "['']", "train.checkpoint_every": "-1", "train.stop_at": "-1",
    "logging.image_every": "-1",
    "team.robots": "[0]", "team.teams": "0", "team.generations": "0", "team.population": "0", "team.sigma": "0",
    "team.lr": "-1", "team.init_from": "''", "team.random_samples": "-1", "team.holdout_teams": "0",
    "team.eval_every": "0",
    "team.units": "metres", "team.extend": "''", "team.extend_from": "-1",
    "collector.backend": "mpi", "collector.workers": "0", "collector.worker_cpus": "0",
}


def _fields():
    """``(key, annotation)`` of every config field (dotted for the groups)."""
    hints = typing.get_type_hints(C.Config)
    for f in dataclasses.fields(C.Config):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            sub = typing.get_type_hints(tp)
            for g in dataclasses.fields(tp):
                yield f"{f.name}.{g.name}", sub[g.name]
        else:
            yield f.name, tp


FIELDS = list(_fields())


def _wrong_type(tp) -> str:
    """A YAML value of the wrong type for annotation ``tp``."""
    if tp is str:
        return "5"
    if tp is bool:
        return "maybe"
    if typing.get_origin(tp) is typing.Literal:
        return "7"
    return "'abc'"  # numbers, lists, optionals and unions: a string fits none of them


def test_every_field_has_a_rule_and_a_bad_value():
    keys = {k for k, _ in FIELDS}
    assert keys == set(C.RULES)
    bools = {k for k, tp in FIELDS if tp is bool}
    assert keys - bools == set(OUT_OF_RANGE), "add the new field to RULES and OUT_OF_RANGE"


def _assert_one_line_error(override: str, tmp_path: Path) -> str:
    run_dir = tmp_path / "run"
    with pytest.raises(InputError) as info:
        # tiny settings first (the tested override, last, wins): a check that failed to fire
        # would otherwise start a whole training run
        train.main(["--run-dir", str(run_dir), "logging.progress=false", "train.episodes=1",
                    "tabular.robots=1", override])
    msg = str(info.value)
    assert "\n" not in msg
    assert not run_dir.exists()  # nothing written
    return msg


@pytest.mark.parametrize("key,tp", FIELDS, ids=[k for k, _ in FIELDS])
def test_wrong_type_is_a_one_line_error(key, tp, tmp_path):
    msg = _assert_one_line_error(f"{key}={_wrong_type(tp)}", tmp_path)
    assert msg.startswith(f"{key}: ")


@pytest.mark.parametrize("key", sorted(OUT_OF_RANGE))
def test_out_of_range_is_a_one_line_error(key, tmp_path):
    msg = _assert_one_line_error(f"{key}={OUT_OF_RANGE[key]}", tmp_path)
    assert msg.startswith(f"{key}: ") or msg.startswith(f"{key.rsplit('.', 1)[0]}.")


def test_error_in_a_file_names_the_file_and_key(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("env: {sensor_range: 0}\n")
    with pytest.raises(InputError) as info:
        C.load_config(cfg)
    assert str(info.value) == f"{cfg}: env.sensor_range: must be >= 1, got 0"


def test_shipped_configs_load():
    for path in sorted((ROOT / "configs").glob("*.yaml")):
        C.load_config(path)


def test_cross_field_checks():
    with pytest.raises(InputError, match="tabular.epsilon_end: must not exceed"):
        C.load_config(None, ["tabular.epsilon_start=0.1", "tabular.epsilon_end=0.2"])
    with pytest.raises(InputError, match="memory.mu: must be three numbers summing to 1"):
        C.load_config(None, ["memory.mu=[0.2, 0.2, 0.2]"])


@pytest.mark.slow
@pytest.mark.parametrize("override,expected", [
    ("env.sensor_range=0", "error: env.sensor_range: must be >= 1, got 0"),
    ("memory.capacity=0", "error: memory.capacity: must be >= 1, got 0"),
    ("env.start=[1]", "error: env.start: must be [row, col], two integers >= 0, got [1]"),
])
def test_cli_bad_override_exit_2_no_traceback(override, expected, tmp_path):
    run_dir = tmp_path / "run"
    rc, _, stderr = run_script("permqn.cli.train", ["--run-dir", str(run_dir), override], cwd=tmp_path)
    assert rc == 2
    assert stderr.strip() == expected
    assert "Traceback" not in stderr and not run_dir.exists()
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_failure_after_start_removes_the_run_dir(tmp_path):
    # a base outside the generated map is found when the trainer draws the map (after the checks
    # that need no map): the run dir made by then must be gone
    run_dir = tmp_path / "run"
    with pytest.raises(InputError, match=r"start \(100, 100\) is out of bounds"):
        train.main(["--run-dir", str(run_dir), "env.start=[100, 100]", "logging.progress=false"])
    assert not run_dir.exists()


# ----------------------------------------------------------------------------------------------
# base: a config as a delta over another
# ----------------------------------------------------------------------------------------------


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_base_by_name_merges_groups_key_by_key_and_replaces_lists(tmp_path):
    variant = _write(tmp_path / "v.yaml", "base: dqn\nname: v\nenv: {batch_size: 8, obs_scales: [1, 3]}\n"
                                          "dqn: {eps_start: 0.5}\n")
    cfg, ref = C.load_config(variant), C.load_config(ROOT / "configs" / "dqn.yaml")
    assert (cfg.name, cfg.env.batch_size, cfg.env.obs_scales, cfg.dqn.eps_start) == ("v", 8, [1, 3], 0.5)
    got, want = C.to_dict(cfg), C.to_dict(ref)
    for group, key in (("env", "batch_size"), ("env", "obs_scales"), ("dqn", "eps_start")):
        got[group].pop(key), want[group].pop(key)
    got.pop("name"), want.pop("name")
    assert got == want  # every other value is the base's, the rest of each group included


def test_base_by_relative_path_chain_and_overrides(tmp_path):
    (tmp_path / "sub").mkdir()
    _write(tmp_path / "a.yaml", "mode: dqn\nenv: {batch_size: 4, obstacle_density: 0.1}\ndqn: {channels: [8, 8]}\n")
    _write(tmp_path / "sub" / "b.yaml", "base: ../a.yaml\nenv: {batch_size: 6}\ndqn: {channels: [4]}\n")
    c = _write(tmp_path / "c.yaml", f"base: {tmp_path / 'sub' / 'b.yaml'}\nenv: {{sensor_range: 2}}\n")
    cfg = C.load_config(c, ["env.batch_size=2"])
    assert (cfg.mode, cfg.env.batch_size, cfg.env.obstacle_density, cfg.env.sensor_range) == ("dqn", 2, 0.1, 2)
    assert cfg.dqn.channels == [4]  # a list replaces the base's, it is not merged
    assert "base" not in C.read_yaml(c)


def test_base_cycle_is_one_line_error_naming_the_file(tmp_path):
    _write(tmp_path / "a.yaml", "base: b.yaml\n")
    _write(tmp_path / "b.yaml", "base: ./a.yaml\n")
    with pytest.raises(InputError) as err:
        C.load_config(tmp_path / "a.yaml")
    assert "cycle" in err.value.problem and "a.yaml -> b.yaml -> a.yaml" in err.value.problem
    assert "\n" not in str(err.value) and err.value.source.endswith("b.yaml")
    _write(tmp_path / "self.yaml", "base: self.yaml\n")
    with pytest.raises(InputError, match="cycle"):
        C.load_config(tmp_path / "self.yaml")


@pytest.mark.parametrize("value, words", [("missing.yaml", "base: 'missing.yaml': no such config file"),
                                          ("no-such-config", "base: no shipped config named 'no-such-config'"),
                                          ("''", "base: must be"), ("[dqn]", "base: must be")])
def test_base_missing_or_bad_names_the_key(tmp_path, value, words):
    path = _write(tmp_path / "v.yaml", f"base: {value}\n")
    with pytest.raises(InputError) as err:
        C.load_config(path)
    assert err.value.source == str(path) and words in err.value.problem
    if value == "no-such-config":
        assert "tabular-plus" in err.value.problem  # the shipped names are listed


def test_base_error_in_base_file_names_that_file(tmp_path):
    _write(tmp_path / "a.yaml", "env: [oops\n")
    path = _write(tmp_path / "v.yaml", "base: a.yaml\n")
    with pytest.raises(InputError) as err:
        C.load_config(path)
    assert err.value.source.endswith("a.yaml") and "invalid YAML" in err.value.problem


def test_train_cli_runs_a_delta_config_and_writes_it_resolved(tmp_path, capsys):
    path = _write(tmp_path / "v.yaml", "base: tabular\nname: delta\ntrain: {episodes: 2, eval_every: 0}\n"
                                       "env: {random_height: 6, random_width: 6}\nlogging: {tensorboard: false}\n")
    train.main(["--config", str(path), "--run-dir", str(tmp_path / "run")])
    written = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    assert "base" not in written and written["name"] == "delta" and written["tabular"]["state"] == "position"
    assert "permqn-eval --policy" in capsys.readouterr().out


def test_shipped_variants_are_deltas_over_dqn():
    """Each DQN variant states only what differs from a shipped config whose chain of bases ends at
    ``dqn``; its resolved config is complete and valid, and a shipped model is named, not a path."""
    for path in sorted((ROOT / "configs").glob("dqn-*.yaml")) + sorted((ROOT / "docs/research/configs").glob("*.yaml")):
        data, chain = yaml.safe_load(path.read_text()), []
        while "base" in data:
            chain.append(data["base"])
            data = yaml.safe_load((ROOT / "configs" / f"{data['base']}.yaml").read_text())
        assert chain and chain[-1] == "dqn", path.name
        cfg = C.load_config(path)
        assert cfg.name == path.stem and cfg.mode == "dqn"
        assert cfg.dqn.init_from is None or "/" not in cfg.dqn.init_from


def test_init_from_takes_a_shipped_models_name():
    cfg = C.load_config(None, ["mode=dqn", "dqn.init_from=cnn-dqn"])
    assert cfg.dqn.init_from == "cnn-dqn"
    with pytest.raises(InputError, match="shipped model's name .*cnn-default"):
        C.load_config(None, ["mode=dqn", "dqn.init_from=no-such-model"])
