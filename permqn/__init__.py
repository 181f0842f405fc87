"""permqn: energy-aware full-coverage exploration of unknown grid maps with PERM-QN.

Modules follow the paper's concepts: :mod:`permqn.maps`, :mod:`permqn.envs` (the world),
:mod:`permqn.rewards` (Eqs 2-10), :mod:`permqn.replay` (Eqs 11-14, Algorithm 2),
:mod:`permqn.memory` (Eqs 15-16, Algorithm 3), :mod:`permqn.agents` (tabular and DQN),
:mod:`permqn.baselines`, :mod:`permqn.metrics` and :mod:`permqn.logging`.
"""

__version__ = "0.1.0"
