"""Every config field is checked for type and range when the config is loaded, and train.py stops
with a one-line error naming the key before it writes anything (SPEC section 7)."""

import dataclasses
import subprocess
import sys
import typing
from pathlib import Path

import pytest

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
    r = subprocess.run([sys.executable, str(ROOT / "train.py"), "--run-dir", str(run_dir), override],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip() == expected
    assert "Traceback" not in r.stderr and not run_dir.exists()
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_failure_after_start_removes_the_run_dir(tmp_path):
    # a base outside the generated map is found when the trainer draws the map (after the checks
    # that need no map): the run dir made by then must be gone
    run_dir = tmp_path / "run"
    with pytest.raises(InputError, match=r"start \(100, 100\) is out of bounds"):
        train.main(["--run-dir", str(run_dir), "env.start=[100, 100]", "logging.progress=false"])
    assert not run_dir.exists()
