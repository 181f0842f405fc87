# A learned agent that manages its own energy (issue 10, point 4; docs/missions.md "The mission
# DQN"). configs/dqn.yaml (then without dqn.lr_end) with:
#  * the return_to_base mission with the dock action (action 4), over a range of budgets: a budget
#    factor drawn per episode in [0.5, 3.0] x n_free (seeded);
#  * what the network needs to come home: the home_distance plane (the known path home / battery),
#    the home_guide channel (the moves that start the shortest known path home) and the home_spare
#    plane (energy beyond that path and a margin of 2, in units of 64 steps), besides the battery;
#  * the paper's terms with constant weights (the energy-aware weights of Eqs 8-10 make a move cost
#    up to ~2 and a new cell pay ~0.1 at a low battery: they say "stop exploring early", the
#    opposite of covering the most before the walk home), plus the mission terms (ours): a dock
#    bonus (x the battery used), a stranding penalty and potential-based shaping on the energy
#    missing for the way home;
#  * warm start from permqn/data/models/cnn-dqn.pt (its exploring layers; the new channels start at 0
#    and the dock's output row fresh), a short epsilon schedule, no trajectory memory (its recalls
#    fire on stagnation, which a trip home is), model selection on generated held-out maps at the
#    issue's two missions (return_to_base 1.0 x n_free; recharge 0.5 x n_free per charge).
# One model serves both missions: trained to come home and dock, it ends a return_to_base episode
# by docking, and with recharge the same dock starts a charge and it goes on exploring.
name: dqn-mission
seed: 0
device: cpu
mode: dqn
env:
  map: random
  random_height: [16, 48]
  random_width: [16, 48]
  obstacle_density: [0.0, 0.3]
  batch_size: 64
  budget_factor: [0.5, 2.0]    # drawn per episode (ours; up to 2.0, not 3.0: more returns per frame)
  return_to_base: true
  dock: true
  obs_crop: 11
  obs_scales: [1, 3, 9]
  obs_global: true
  obs_guide: true
  obs_home: true
  obs_home_guide: true
reward:
  coverage_modulation: literal
  decay_factor: 0.9998
  period: 50.0
  path_length_mode: step
  path_sign: -1.0
  energy_mode: delta
  energy_aware: false          # constant weights (see above)
  constant_weights: [1.0, 0.1, 0.1]
  revisit_penalty: 0.1
  bump_penalty: 0.3
  guide_shaping: 0.2
  return_bonus: 5.0            # covered and home
  dock_bonus: 2.0              # x the battery fraction used: a late dock pays, an early one little
  stranded_penalty: 10.0
  home_shaping: 3.0            # -3 per unit of energy missing for the way home (potential-based): more than
                               # a new cell pays (~0.8 + 0.2 guide), so at the point of no return the way
                               # home is the best move (1.0 was not: exploring on until stranded paid more)
replay:
  sampler: uniform
  capacity: 50000
  n_step: 5
  gamma: 0.9
  time_decay: 0.9998
  epsilon: 0.01
  batch_size: 128
memory:
  enabled: false
dqn:
  channels: [32, 64, 64]
  hidden: 256
  lr: 0.00025
  gamma: 0.98
  double_dqn: true
  loss: smooth_l1
  target_update: soft
  tau: 0.005
  grad_clip: 10.0
  eps_start: 0.2               # warm start: the exploring part is learned already
  eps_end: 0.02
  eps_frames: 150000
  frames_per_batch: 1024
  updates_per_batch: 4
  replay_ratio: 0.015625       # 1/64, as configs/dqn.yaml
  n_step: 1
  warmup_frames: 5000
  eval_random: [[24, 24, 0.1, 4], [32, 32, 0.2, 4]]   # 8 held-out generated maps
  eval_missions: [[1.0, 0], [0.5, 20]]                # the issue's two missions
  eval_epsilon: 0.2
  eval_breaker: guide
  threads: 1
  mask_known_obstacles: true   # also masks the dock away from the base
  init_from: permqn/data/models/cnn-dqn.pt
train:
  total_frames: 700000
  eval_every: 100000
  eval_episodes: 1
  checkpoint_every: 100000
  keep_best: true
logging:
  tensorboard: true
  image_every: 0
  progress: false
