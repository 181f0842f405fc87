"""Bad inputs end in one :class:`InputError` line naming the key or file, never in a traceback:
list values checked element by element, the memory guard before a generated map is drawn, and
files that are not what their option expects. In-process (``main`` raises what the CLI prints on one
line with exit code 2)."""

from __future__ import annotations

import pytest

from permqn.cli import eval as eval_cli
from permqn.cli import train
from permqn.common.config import load_config
from permqn.common.errors import InputError
from permqn.common.maps import shipped_map

MAP = str(shipped_map("empty-32-32"))


@pytest.mark.parametrize("override,message", [
    ("memory.mu=[a,b,c]", "memory.mu: entry [0]: expected a number, got 'a'"),
    ("memory.mu=[[1],0,0]", "memory.mu: entry [0]: expected a number, got [1]"),
    ("memory.mu=[0.5,0.3]", "memory.mu: must be a list of 3 numbers"),
    ("memory.mu=[.nan,0.5,0.5]", "memory.mu: entry [0]: expected a finite number"),
    ("reward.constant_weights=[1,x,1]", "reward.constant_weights: entry [1]: expected a number"),
    ("env.start=[true,1]", "env.start: entry [0]: expected an integer, got True"),
    ("env.start=[1,2,3]", "env.start: must be [row, col]"),
    ("env.obs_scales=[1,2.5]", "env.obs_scales: entry [1]: expected an integer, got 2.5"),
    ("env.random_height=[a,8]", "env.random_height: entry [0]: expected an integer"),
    ("env.random_height=[[2,3],4]", "env.random_height: entry [0]: expected an integer, got [2, 3]"),
    ("env.budget_factor=[1,x]", "env.budget_factor: entry [1]: expected a number"),
    ("dqn.channels=[32,true]", "dqn.channels: entry [1]: expected an integer, got True"),
    ("dqn.eval_random=[[24,24,0.1]]", "dqn.eval_random: entry [0]: expected a list of 4 entries"),
    ("dqn.eval_random=[[24,24,x,1]]", "dqn.eval_random: entry [0][2]: expected a number, got 'x'"),
    ("dqn.eval_random=[5]", "dqn.eval_random: entry [0]: expected a list, got 5"),
    ("dqn.eval_missions=[[1.0,true]]", "dqn.eval_missions: entry [0][1]: expected an integer, got True"),
    ("dqn.ignore_channels=[1]", "dqn.ignore_channels: entry [0]: expected a string, got 1"),
    ("train.eval_maps=[1]", "train.eval_maps: entry [0]: expected a string, got 1"),
])
def test_bad_list_element_override_is_a_one_line_error(override, message):
    with pytest.raises(InputError) as err:
        load_config(None, [override])
    assert str(err.value).startswith(message), str(err.value)
    assert "\n" not in str(err.value)


def test_bad_list_element_in_a_file_names_the_file(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("memory:\n  mu: [0.5, x, 0.2]\ndqn:\n  eval_random: [[24, 24, 0.1, 2]]\n")
    with pytest.raises(InputError, match=r"c\.yaml: memory\.mu: entry \[1\]: expected a number, got 'x'"):
        load_config(path)


def test_list_elements_keep_their_yaml_values():
    cfg = load_config(None, ["memory.mu=[1, 0, 0]", "env.budget_factor=[1, 2]", "dqn.eval_random=[[8, 8, 0, 1]]"])
    assert cfg.memory.mu == [1, 0, 0] and all(type(v) is int for v in cfg.memory.mu)
    assert cfg.env.budget_factor == [1, 2] and cfg.dqn.eval_random == [[8, 8, 0, 1]]
    assert isinstance(cfg.dqn.eval_random[0], list)


@pytest.mark.parametrize("random_args", [["100000", "100000", "0.2", "1"], ["3000", "3000", "0.2", "100000"]])
def test_eval_random_too_large_for_memory(random_args):
    with pytest.raises(InputError, match=r"^--random: needs about .* GiB .* generated maps"):
        eval_cli.main(["--policy", "frontier", "--random", *random_args])


def test_train_held_out_maps_too_large_for_memory(tmp_path):
    run_dir = tmp_path / "run"
    with pytest.raises(InputError, match=r"^dqn\.eval_random: needs about"):
        train.main(["--config", "dqn", "--run-dir", str(run_dir), "dqn.eval_random=[[100000, 100000, 0.1, 2]]"])
    assert not run_dir.exists()


def test_train_random_map_too_large_for_memory(tmp_path):
    with pytest.raises(InputError, match=r"^env\.random_height: needs about"):
        train.main(["--run-dir", str(tmp_path / "run"), "env.map=random", "env.random_height=100000",
                    "env.random_width=100000"])


def _files(tmp_path):
    (tmp_path / "fake.pt").write_text("not a checkpoint")
    (tmp_path / "empty.map").write_text("")
    (tmp_path / "garbage.map").write_bytes(bytes(range(256)) * 4)
    (tmp_path / "nomaps").mkdir()
    (tmp_path / "list.yaml").write_text("- a\n- b\n")
    (tmp_path / "dir.yaml").mkdir()
    return tmp_path


@pytest.mark.parametrize("argv,named", [
    (["--policy", "{d}/fake.pt", "--maps", MAP], "fake.pt: not a readable checkpoint"),
    (["--policy", "{d}/nomaps", "--maps", MAP], "nomaps: checkpoint not found"),
    (["--policy", "no-such-model", "--maps", MAP], "--policy: no shipped model named 'no-such-model'"),
    (["--policy", "frontier", "--maps", "{d}/empty.map"], "empty.map: empty file"),
    (["--policy", "frontier", "--maps", "{d}/garbage.map"], "garbage.map: not a text file"),
    (["--policy", "frontier", "--maps", "{d}/nomaps"], "nomaps: directory has no map file"),
    (["--policy", "frontier", "--maps", "{d}/list.yaml"], "list.yaml: expected a YAML mapping"),
    (["--policy", "frontier", "--maps", MAP, "--start", "0", "40"], "start (0, 40) is out of bounds"),
])
def test_eval_bad_files_are_one_line_errors(tmp_path, argv, named):
    d = _files(tmp_path)
    with pytest.raises(InputError) as err:
        eval_cli.main([a.format(d=d) for a in argv])
    assert named in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("config,named", [
    ("{d}/list.yaml", "list.yaml: config must be a mapping"),
    ("{d}/dir.yaml", "dir.yaml: config file not found"),
    ("{d}/garbage.map", "garbage.map: cannot read config"),
])
def test_train_bad_config_files_are_one_line_errors(tmp_path, config, named):
    d = _files(tmp_path)
    with pytest.raises(InputError) as err:
        train.main(["--config", config.format(d=d), "--run-dir", str(d / "run")])
    assert named in str(err.value) and not (d / "run").exists()
