"""Ensembles of Q-networks (permqn.learners.ensemble, scripts/ensemble_models.py)."""

from pathlib import Path

import pytest
import torch

from conftest import run_script

from permqn.common.checkpoint import read_checkpoint
from permqn.learners import checkpoint_policy, dqn, imitation
from permqn.learners.ensemble import QEnsemble, ensemble_checkpoint
from permqn.common.config import load_config
from permqn.envs.coverage import make_env
from permqn.common.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
TINY = ["env.random_height=[8, 10]", "env.random_width=[8, 10]", "env.batch_size=3", "dqn.channels=[8, 16]",
        "dqn.hidden=16"]


def _student(tmp_path, seed, extra=()):
    """A small, untrained mission student's checkpoint (its weights depend on the seed)."""
    cfg = load_config(ROOT / "configs/dqn-mission-guided.yaml", TINY + [f"seed={seed}", *extra])
    torch.manual_seed(seed)
    env = make_env(cfg.env, cfg.reward, seed=1)
    qnet = dqn.make_qnet(cfg, env.n_channels)
    path = tmp_path / f"s{seed}.pt"
    imitation.save_student(path, cfg, qnet, env, history=[], teacher="warnsdorff")
    return path, cfg, env


@pytest.mark.parametrize("k", [1, 3])
def test_ensemble_is_the_mean_of_its_members(k):
    torch.manual_seed(0)
    members = [dqn.QNetwork(4, 5, channels=(4,), hidden=8, n_actions=4) for _ in range(k)]
    obs = torch.randint(0, 256, (2, 4, 5, 5), dtype=torch.uint8)
    want = sum(m(obs) for m in members) / k
    assert torch.allclose(QEnsemble(members)(obs), want)
    with pytest.raises(ValueError):
        QEnsemble([])


def test_ensemble_checkpoint_acts_on_the_mean_of_the_members(tmp_path):
    from permqn.common import checkpoint

    (a, cfg, env), (b, _, _) = _student(tmp_path, 0), _student(tmp_path, 1)
    old = read_checkpoint(a)  # a checkpoint saved before an option existed: the default is assumed
    del old["config"]["env"]["obs_home_closer"]
    checkpoint.save(old, a)
    ckpt = ensemble_checkpoint([a, b])
    assert ckpt["ensemble"] == 2 and [m["seed"] for m in ckpt["members"]] == [0, 1]
    out = tmp_path / "ens.pt"
    checkpoint.save(ckpt, out)
    env_kwargs, make = checkpoint_policy(out)
    td = env.reset()
    acted = make(env)(td.clone())
    qa = dqn.qnet_from_checkpoint(cfg, read_checkpoint(a), a, env.n_channels, env.channel_names)
    qb = dqn.qnet_from_checkpoint(cfg, read_checkpoint(b), b, env.n_channels, env.channel_names)
    with torch.no_grad():
        va, vb = qa(td["observation"]), qb(td["observation"])
    assert not torch.allclose(va, vb)  # two different networks ...
    assert torch.allclose(acted["action_value"], (va + vb) / 2)  # ... and the policy acts on their mean
    assert torch.equal(acted["action"].reshape(-1), ((va + vb) / 2).argmax(-1))
    assert not any(k in ckpt for k in ("optimizer", "loss", "imitation", "frames"))  # not a training state
    with pytest.raises(InputError, match="cannot be trained on"):
        dqn.single_network_state(read_checkpoint(out), out)


@pytest.mark.slow
def test_members_must_see_the_same_observation(tmp_path):
    a, _, _ = _student(tmp_path, 0)
    b, _, _ = _student(tmp_path, 1, extra=["env.obs_home_closer=true"])
    with pytest.raises(InputError, match="channel_names|env_kwargs"):
        ensemble_checkpoint([a, b])
    with pytest.raises(InputError, match="at least two"):
        ensemble_checkpoint([a])
    with pytest.raises(InputError, match="listed twice"):
        ensemble_checkpoint([a, a])
    c, _, _ = _student(tmp_path, 2, extra=["dqn.hidden=32"])
    with pytest.raises(InputError, match="config differs"):
        ensemble_checkpoint([_student(tmp_path, 3)[0], c])
    out = tmp_path / "ens.pt"
    rc, _, stderr = run_script("scripts/ensemble_models.py", [str(a), str(b), "--out", str(out)])
    assert rc == 2
    assert stderr.strip().count("\n") == 0 and str(b) in stderr and "Traceback" not in stderr
    assert not out.exists()
