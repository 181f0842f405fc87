"""The one atomic-write and checkpoint module: atomic replace, permissions, weights_only loads,
and a checkpoint with its JSON summary kept consistent."""

import json
from fractions import Fraction
import os
import stat

import pytest
import torch

from permqn.common import checkpoint
from permqn.common.errors import InputError


def test_save_load_weights_only_and_group_readable(tmp_path):
    path = tmp_path / "sub" / "ck.pt"
    checkpoint.save({"kind": "tabular", "q": torch.arange(4.0), "n": 3}, path)
    mode = stat.S_IMODE(os.stat(path).st_mode)
    assert mode & stat.S_IRGRP and mode & stat.S_IROTH
    ck = checkpoint.load(path)
    assert torch.equal(ck["q"], torch.arange(4.0)) and ck["n"] == 3
    assert [p.name for p in path.parent.iterdir()] == ["ck.pt"]  # no temporary file left


def test_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "out.json"
    checkpoint.write_json(path, {"a": 1})

    def boom(f):
        f.write("{half")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        checkpoint.atomic_write(path, boom)
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_load_bad_files_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="checkpoint not found"):
        checkpoint.load(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(InputError, match="not a readable checkpoint"):
        checkpoint.load(tmp_path / "junk.pt")
    torch.save({"x": Fraction(1, 3)}, tmp_path / "pickle.pt")  # a pickled object: weights_only refuses it
    with pytest.raises(InputError, match="not a readable checkpoint"):
        checkpoint.load(tmp_path / "pickle.pt")


def test_checkpoint_and_json_as_one_step(tmp_path):
    pt, js = tmp_path / "best.pt", tmp_path / "best.json"
    checkpoint.save_with_json({"kind": "dqn", "w": torch.ones(2)}, pt, js, {"score": 1.0})
    assert json.loads(js.read_text()) == {"score": 1.0}
    assert checkpoint.load(pt)["json"] == {"score": 1.0}
    assert not checkpoint.repair_json(pt, js)
    # a kill between the two moves: the new JSON next to the old checkpoint -> repaired back
    checkpoint.write_json(js, {"score": 2.0})
    assert checkpoint.repair_json(pt, js)
    assert json.loads(js.read_text()) == {"score": 1.0}
