# The first neural recipe: 16 robots, 256 frames per batch, replay ratio 1/64 (4 updates of 128
# per batch), a constant learning rate. Its held-out quality peaked at 50k frames and fell to 1.93
# at 300k (docs/research/neural.md, "Why the held-out quality falls"). Reproduces the first row of
# bench/train_throughput.py's table (docs/research/results.md) and docs/research/neural.md's tables of that recipe:
#   permqn-train --config docs/research/configs/dqn-v1.yaml
base: dqn
name: dqn-v1
env:
  batch_size: 16               # robots stepped together by the collector
dqn:
  lr_end: null                 # a constant learning rate
  frames_per_batch: 256
  replay_ratio: 0.0            # off: updates_per_batch (4) per batch of 256 frames = 1/64
train:
  eval_every: 50000
