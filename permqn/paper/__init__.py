"""The paper's parts, each a set of pure functions naming their equations plus the torchrl pieces
built on them: the reward (:mod:`~permqn.paper.rewards`, Eqs 2-10), the prioritized replay
(:mod:`~permqn.paper.replay`, Eqs 11-14, Algorithm 2) and the trajectory memory
(:mod:`~permqn.paper.memory`, Eqs 15-16, Algorithm 3)."""
