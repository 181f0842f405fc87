"""permqn: energy-aware full-coverage exploration of unknown grid maps with PERM-QN.

The package is laid out by layer; a layer imports only the layers above it in this list:

* :mod:`permqn.common` -- errors, configs, map files, checkpoints, logging, shipped names.
* :mod:`permqn.world` -- the batched grid world: cells, core dynamics, compiled kernels, the
  breadth-first search, observation, guide, mission rules.
* :mod:`permqn.paper` -- the paper's reward (Eqs 2-10), replay (Eqs 11-14) and memory (Eqs 15-16).
* :mod:`permqn.envs` -- the torchrl env over the world, its Gymnasium adapter, the collectors.
* :mod:`permqn.planners` -- frontier, warnsdorff, boustrophedon, the known-map reference, the shield.
* :mod:`permqn.evaluation` -- greedy episodes on maps, the metrics, the figures.
* :mod:`permqn.learners` -- tabular PERM-QN, the DQN, imitation, evolution strategies, ensembles.
* :mod:`permqn.cli` -- ``permqn-train`` and ``permqn-eval``.

The documented public modules ``permqn.maps``, ``permqn.rewards``, ``permqn.replay``,
``permqn.memory`` and ``permqn.gym`` re-export their layer's module under that name.
"""

__version__ = "0.1.0"
