# The learned explorer of issue 9 (docs/neural.md, "Guide actions"): configs/dqn.yaml (then without dqn.lr_end) with the
# network choosing only among the guide's moves (dqn.guide_actions: the moves that start a shortest
# known path to the nearest unknown or unvisited cell, frontier's candidates). The planner proposes,
# the network picks which of the tied moves to take: it learns the tie-break that frontier leaves to
# action order. Every guide move shortens the way to a target, so coverage needs no loop breaker
# (eval_epsilon 0) and no trajectory memory (its recall would override the choice). Warm start from
# permqn/data/models/cnn-dqn.pt (its layers read the same observation), short epsilon schedule.
name: dqn-guided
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
                               # maps: docs/neural.md and the ablation in docs/results.md
replay:
  # uniform for the shipped model: with the paper's Eq 11 priority (sampler: perm) transitions with a
  # negative multi-step return sit at the epsilon floor (almost never replayed, and dropped by
  # Algorithm 2's full-buffer rule), so revisits and loops are hardly learned; see docs/neural.md
  # and the ablation in docs/results.md.
  sampler: uniform
  capacity: 50000
  n_step: 5
  gamma: 0.9
  time_decay: 0.9998           # Eq 11; 0.999**s would starve late-episode transitions on big maps
  epsilon: 0.01
  batch_size: 128
memory:
  enabled: false               # its recall would override the network's choice
dqn:
  channels: [32, 64, 64]
  hidden: 256
  lr: 0.00025                  # 5e-4 learned as fast but its held-out quality swung more (docs/neural.md)
  gamma: 0.98
  double_dqn: true
  loss: smooth_l1
  target_update: soft
  tau: 0.005
  grad_clip: 10.0
  eps_start: 0.3              # warm start: the network reads the guide already
  eps_end: 0.02
  eps_frames: 100000
  frames_per_batch: 1024
  updates_per_batch: 4
  replay_ratio: 0.00390625     # gradient updates per env frame (1/256; configs/dqn.yaml: 4 per 256 = 1/64)
  n_step: 1
  warmup_frames: 5000
  eval_random: [[24, 24, 0.1, 4], [32, 32, 0.2, 4]]   # 8 held-out generated maps
  eval_epsilon: 0.0            # no loop breaker: guide moves always make progress
  threads: 1
  mask_known_obstacles: true   # moves into known obstacles are masked (ours; docs/neural.md)
  guide_actions: true          # the network picks among the guide's moves only (ours; issue 9)
  init_from: permqn/data/models/cnn-dqn.pt
train:
  total_frames: 300000
  eval_every: 50000
  eval_episodes: 1
  checkpoint_every: 50000
  keep_best: true              # best.pt = the best periodic held-out evaluation (what ships)
logging:
  tensorboard: true
  image_every: 2
  progress: true
