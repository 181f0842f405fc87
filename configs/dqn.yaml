# Neural PERM-QN: CNN Q-network (torchrl DQNLoss), the paper's priority as a replay Sampler,
# trajectory memory as a policy module. Every value here is ours (the paper's tables are missing);
# docs/research/neural.md gives the reasons. The shipped model cnn-dqn was trained with this file by
# scripts/train_dqn_model.sh (its best.pt: the best periodic held-out evaluation).
# The training loop steps 64 robots and collects 1024 frames per batch with a replay ratio of 1/256,
# and the learning rate falls linearly to 0 over the run (dqn.lr_end): with a constant rate the
# held-out quality drifted and spiked after the epsilon floor; with the decay it is flat from 100k
# frames to the end (3 seeds, docs/research/neural.md).
# The other dqn-* configs start from this one (base: dqn) and state only what they change.
name: dqn
seed: 0
device: cpu
mode: dqn
env:
  map: random
  random_height: [16, 48]      # mixed sizes ...
  random_width: [16, 48]
  obstacle_density: [0.0, 0.3] # ... and densities
  batch_size: 64               # robots stepped together by the collector
  budget_factor: 3.0           # energy budget 3 x n_free, as eval.py
  obs_crop: 11
  obs_scales: [1, 3, 9]
  obs_global: true
  obs_guide: true              # the guide channel: moves towards the nearest unknown/unvisited cell (ours)
reward:
  # The paper's terms (Eqs 2-10) with penalties, in the forms that learn: literal Eq 2 (pure decay)
  # with a slow decay (0.999**s is ~0 after a few thousand steps on big maps), Eq 4 paid as its
  # change (the literal per-step Eq 4 is a bonus for staying alive), energy-aware weights (Eqs 8-10).
  coverage_modulation: literal
  decay_factor: 0.9998
  period: 50.0
  path_length_mode: step
  path_sign: -1.0
  energy_mode: delta
  energy_aware: true
  revisit_penalty: 0.1
  bump_penalty: 0.3
  guide_shaping: 0.2           # +0.2 per step closer to the nearest target, -0.2 per step away (ours,
                               # potential-based); with obs_guide it is what makes the model finish
                               # maps: docs/research/neural.md and the ablation in docs/research/results.md
replay:
  # uniform for the shipped model: with the paper's Eq 11 priority (sampler: perm) transitions with a
  # negative multi-step return sit at the epsilon floor (almost never replayed, and dropped by
  # Algorithm 2's full-buffer rule), so revisits and loops are hardly learned; see docs/research/neural.md
  # and the ablation in docs/research/results.md.
  sampler: uniform
  capacity: 50000
  n_step: 5
  gamma: 0.9
  time_decay: 0.9998           # Eq 11; 0.999**s would starve late-episode transitions on big maps
  epsilon: 0.01
  batch_size: 128
memory:
  enabled: true
  capacity: 20
  window: 10
  repeat_limit: 3
dqn:
  channels: [32, 64, 64]
  hidden: 256
  lr: 0.00025                  # 5e-4 learned as fast but its held-out quality swung more (docs/research/neural.md)
  lr_end: 0.0                  # ... falling linearly to 0 at train.total_frames (ours; docs/research/neural.md)
  gamma: 0.98
  double_dqn: true
  loss: smooth_l1
  target_update: soft
  tau: 0.005
  grad_clip: 10.0
  eps_start: 1.0
  eps_end: 0.05
  eps_frames: 150000
  frames_per_batch: 1024
  updates_per_batch: 4
  replay_ratio: 0.00390625     # gradient updates per env frame (1/256: 4 updates of 128 per 1024 frames)
  n_step: 1
  warmup_frames: 5000
  eval_random: [[24, 24, 0.1, 4], [32, 32, 0.2, 4]]   # 8 held-out generated maps
  eval_epsilon: 0.2
  eval_breaker: guide          # the loop breaker takes a guide move, not a random one (ours; docs/research/neural.md)
  threads: 1
  mask_known_obstacles: true   # moves into known obstacles are masked (ours; docs/research/neural.md)
train:
  total_frames: 300000
  eval_every: 25000
  eval_episodes: 1
  checkpoint_every: 50000
  keep_best: true              # best.pt = the best periodic held-out evaluation (what ships)
logging:
  tensorboard: true
  image_every: 2
  progress: true
