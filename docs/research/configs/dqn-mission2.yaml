# Reproduces docs/missions.md's run `mission4` (stage 2 of the mission DQN, not shipped):
#   permqn-train --config docs/research/configs/dqn-mission2.yaml --run-dir runs/mission4
# dqn-mission continued from the shipped cnn-mission (its 700k frames) with
#  * recharge episodes mixed into training: 30 % of the episodes may charge (up to 20 charges,
#    env.recharge_fraction, drawn per episode, seeded), the others are return_to_base ones as before;
#  * training maps up to 64 x 64 (dqn-mission's go up to 48; lak307d, 84 x 84, is where cnn-mission
#    was stranded);
#  * a low epsilon (0.05 -> 0.01 over 300k frames: the behaviour is learned, the run refines it).
# Model selection as before: the 8 generated held-out maps at both missions (never the shipped maps).
# Result (docs/missions.md, run mission4): better than cnn-mission on the held-out maps and with
# recharge on the shipped maps, worse in return_to_base on lak307d: not shipped.
base: dqn-mission
name: dqn-mission2
env:
  random_height: [16, 64]
  random_width: [16, 64]
  recharge: 20                 # at most 20 charges (as the evaluation) ...
  recharge_fraction: 0.3       # ... in 30 % of the episodes; the others return_to_base (ours)
dqn:
  eps_start: 0.05              # continued from cnn-mission: the behaviour is learned
  eps_end: 0.01
  eps_frames: 300000
  init_from: cnn-mission
train:
  total_frames: 1600000
