"""``train/recalls`` of the DQN trainer counts training recalls only: an evaluation's recalls are
reported apart and do not leak into the memory's counter."""

import torch

from permqn.learners import dqn
from permqn.learners.dqn import evaluation as dqn_evaluation
from permqn.common.config import load_config
from permqn.paper.memory import TrajectoryMemory


def test_evaluation_recalls_are_not_training_recalls(monkeypatch):
    cfg = load_config(None, ["mode=dqn", "env.batch_size=2", "dqn.eval_random=[[6, 6, 0.1, 1]]",
                             "train.eval_episodes=2", "dqn.channels=[4]", "dqn.hidden=8"])
    memory = TrajectoryMemory(4)
    memory.recalls = 5  # recalls of training so far

    def counting_policy(cfg, qnet, env, memory=None, seed=0):
        def policy(td):  # a recall fires at every evaluation step
            memory.recalls += 1
            return td.set("action", torch.zeros(env.B, dtype=torch.long))
        return policy

    monkeypatch.setattr(dqn_evaluation, "greedy_policy", counting_policy)  # the policy evaluate() builds
    result, _ = dqn.evaluate(cfg, qnet=torch.nn.Linear(1, 1), memory=memory, seed=0)
    assert result["recalls"] > 0
    assert memory.recalls == 5
    assert {"coverage", "coverage_std", "coverage_count"} <= set(result["aggregate"])
