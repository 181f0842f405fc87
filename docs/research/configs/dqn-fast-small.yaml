# dqn (64 robots per batch) at dqn-v1's replay ratio (1/64 updates per frame) with a 4x cheaper
# network (conv 16-32-32, hidden 128: half the update time on CPU), 3-step targets and a 200k replay:
# the candidate for 3x frames/s at the same updates per frame, trained once (seed 0; docs/research/neural.md,
# run D). Reproduces the third row of bench/train_throughput.py's table (docs/research/results.md) and run D:
#   permqn-train --config docs/research/configs/dqn-fast-small.yaml
base: dqn
name: dqn-fast-small
replay:
  capacity: 200000
dqn:
  channels: [16, 32, 32]
  hidden: 128
  lr_end: null                 # a constant learning rate
  replay_ratio: 0.015625       # gradient updates per env frame (1/64)
  n_step: 3
train:
  eval_every: 50000
