"""Neural PERM-QN: a map-size independent CNN Q-network trained with torchrl.

One module per part, each importing only the ones before it:

* :mod:`~permqn.learners.dqn.masks` -- action masks read off the observation (known obstacles, the
  guide's moves, the dock away from the base) and the channels each option reads.
* :mod:`~permqn.learners.dqn.network` -- :class:`QNetwork` (a small CNN over the env's
  ``"observation"``) and its factories :func:`make_qnet` and :func:`make_actor` (torchrl's
  ``QValueActor``); loading stored weights.
* :mod:`~permqn.learners.dqn.loss` -- :func:`make_loss` (torchrl's ``DQNLoss``, double DQN optional,
  or :class:`FusedDQNLoss`), the target-network updater, :func:`build_learner` and one gradient step
  (:func:`learner_update`).
* :mod:`~permqn.learners.dqn.buffer` -- :func:`make_replay_buffer` (``replay.sampler``: ``perm``, the
  paper's Eq 11 priority through :mod:`permqn.paper.replay`; ``td``; ``uniform``) and the
  transitions written to it (n-step windows, priorities).
* :mod:`~permqn.learners.dqn.memory` -- the trajectory memory of :mod:`permqn.paper.memory` as a
  policy module, and the recorder that fills it from collected batches.
* :mod:`~permqn.learners.dqn.exploration` -- epsilon-greedy (:func:`make_exploration`) and the
  evaluation's loop breaker :class:`StagnationEpsilon`.
* :mod:`~permqn.learners.dqn.policy` -- the greedy policy that is evaluated.
* :mod:`~permqn.learners.dqn.checkpoint` -- what a checkpoint holds, :func:`export_checkpoint`,
  :func:`policy_from_checkpoint` for ``eval.py``.
* :mod:`~permqn.learners.dqn.evaluation` -- the periodic greedy evaluation on held-out maps.
* :mod:`~permqn.learners.dqn.plotting` -- learning curves from a run's TensorBoard events.
* :mod:`~permqn.learners.dqn.train` -- :func:`train`, the training loop built from the factories.

Every default value is ours (the paper's parameter tables are not in the text we implement).
"""

from permqn.learners.dqn.masks import (
    MASK_PENALTY, ActionMask, base_channel, blocked_actions, blocked_moves, env_n_actions,
    guide_action_channel, guide_channel, guide_moves_of, home_guide_action_channel, neighbour_values,
    obstacle_channel, off_guide,
)
from permqn.learners.dqn.network import (
    QNetwork, init_from_checkpoint, make_actor, make_qnet, qnet_from_checkpoint, single_network_state,
)
from permqn.learners.dqn.loss import (
    FusedDQNLoss, Learner, build_learner, learner_update, learning_rate_at, make_loss,
    make_target_updater, updates_due,
)
from permqn.learners.dqn.buffer import (
    TD_FALLBACK_BASE, TRANSITION_KEYS, make_replay_buffer, n_step_transitions, transition_priorities,
    transitions, update_priorities,
)
from permqn.learners.dqn.memory import InitFlag, TrajectoryRecorder, make_memory_module, signature_fn
from permqn.learners.dqn.exploration import StagnationEpsilon, epsilon_at, make_exploration
from permqn.learners.dqn.policy import GreedyQ, PolicyChain, greedy_policy
from permqn.learners.dqn.checkpoint import (
    checkpoint_config, env_obs_kwargs, export_checkpoint, policy_from_checkpoint, training_state,
    weights_only,
)
from permqn.learners.dqn.evaluation import BEST_STEPS_WEIGHT, evaluate, selection_score
from permqn.learners.dqn.plotting import figure_rgb, plot_eval_curves, plot_learning_curve, read_scalars
from permqn.learners.dqn.train import REWARD_PARTS, WORKER_SEED_STRIDE, Progress, train, worker_env

__all__ = [
    "MASK_PENALTY", "ActionMask", "base_channel", "blocked_actions", "blocked_moves", "env_n_actions",
    "guide_action_channel", "guide_channel", "guide_moves_of", "home_guide_action_channel", "neighbour_values",
    "obstacle_channel", "off_guide",
    "QNetwork", "init_from_checkpoint", "make_actor", "make_qnet", "qnet_from_checkpoint", "single_network_state",
    "FusedDQNLoss", "Learner", "build_learner", "learner_update", "learning_rate_at", "make_loss",
    "make_target_updater", "updates_due",
    "TD_FALLBACK_BASE", "TRANSITION_KEYS", "make_replay_buffer", "n_step_transitions", "transition_priorities",
    "transitions", "update_priorities",
    "InitFlag", "TrajectoryRecorder", "make_memory_module", "signature_fn",
    "StagnationEpsilon", "epsilon_at", "make_exploration",
    "GreedyQ", "PolicyChain", "greedy_policy",
    "checkpoint_config", "env_obs_kwargs", "export_checkpoint", "policy_from_checkpoint", "training_state",
    "weights_only",
    "BEST_STEPS_WEIGHT", "evaluate", "selection_score",
    "figure_rgb", "plot_eval_curves", "plot_learning_curve", "read_scalars",
    "REWARD_PARTS", "WORKER_SEED_STRIDE", "Progress", "train", "worker_env",
]
