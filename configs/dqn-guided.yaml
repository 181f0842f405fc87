# The learned explorer (docs/research/neural.md, "Guide actions"): the network chooses only among the guide's
# moves (dqn.guide_actions: the moves that start a shortest known path to the nearest unknown or
# unvisited cell, frontier's candidates). The planner proposes, the network picks which of the tied
# moves to take: it learns the tie-break that frontier leaves to action order. Every guide move
# shortens the way to a target, so coverage needs no loop breaker (eval_epsilon 0) and no trajectory
# memory (its recall would override the choice). Warm start from the shipped cnn-dqn (its layers
# read the same observation), a short epsilon schedule, a constant learning rate.
# The shipped cnn-guided and cnn-default are this network trained by imitation
# (scripts/train_guided_model.sh, scripts/train_default_model.sh).
base: dqn
name: dqn-guided
memory:
  enabled: false               # its recall would override the network's choice
dqn:
  lr_end: null                 # a constant learning rate
  eps_start: 0.3               # warm start: the network reads the guide already
  eps_end: 0.02
  eps_frames: 100000
  eval_epsilon: 0.0            # no loop breaker: guide moves always make progress
  eval_breaker: random         # (unused with eval_epsilon 0)
  guide_actions: true          # the network picks among the guide's moves only (ours)
  init_from: cnn-dqn           # a shipped model's name, or a path to a .pt checkpoint
train:
  eval_every: 50000
