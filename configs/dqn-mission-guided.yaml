# The learned mission agent (docs/missions.md, "The guided mission model"): the guide-restricted
# network of dqn-guided with the mission channels and rewards of dqn-mission, trained by DAgger
# imitation of Warnsdorff + the safe-return shield (scripts/train_mission_model.sh; the shipped
# cnn-mission-guided). The network chooses among the guide's moves, the moves of a shortest known
# path home (home_guide) and the dock (at the base only): when to turn home, when to dock and where
# to explore are its own decisions; in evaluation no shield acts for it. Training maps go up to
# 64 x 64 and 30 % of the episodes may recharge.
base: dqn-mission
name: dqn-mission-guided
env:
  random_height: [16, 64]
  random_width: [16, 64]
  recharge: 20                 # at most 20 charges (as the evaluation) ...
  recharge_fraction: 0.3       # ... in 30 % of the episodes; the others return_to_base (ours)
dqn:
  eps_start: 0.05              # the behaviour is learned by imitation
  eps_end: 0.01
  eps_frames: 300000
  eval_epsilon: 0.0            # no loop breaker
  eval_breaker: random         # (unused with eval_epsilon 0)
  guide_actions: true          # guide moves, the way home's and the dock (ours)
  init_from: null              # trained by imitation, from scratch
train:
  total_frames: 1600000
