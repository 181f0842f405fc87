# Stage 2 of the mission DQN (issue 10, point 4; docs/missions.md "The mission DQN", run `mission4`):
# configs/dqn-mission.yaml continued from permqn/data/models/cnn-mission.pt (its 700k frames) with
#  * recharge episodes mixed into training: 30 % of the episodes may charge (up to 20 charges,
#    env.recharge_fraction, drawn per episode, seeded), the others are return_to_base ones as before;
#  * training maps up to 64 x 64 (was 48: lak307d, 84 x 84, is where cnn-mission was stranded);
#  * a low epsilon (0.05 -> 0.01 over 300k frames: the behaviour is learned, the run refines it).
# Model selection as before: the 8 generated held-out maps at both missions (never the shipped maps).
# Result (docs/missions.md, run mission4): better than cnn-mission.pt on the held-out maps and with
# recharge on the shipped maps, worse in return_to_base on lak307d: not shipped.
name: dqn-mission2
seed: 0
device: cpu
mode: dqn
env:
  map: random
  random_height: [16, 64]
  random_width: [16, 64]
  obstacle_density: [0.0, 0.3]
  batch_size: 64
  budget_factor: [0.5, 2.0]    # drawn per episode (ours; up to 2.0, not 3.0: more returns per frame)
  return_to_base: true
  dock: true
  recharge: 20                 # at most 20 charges (as the evaluation) ...
  recharge_fraction: 0.3       # ... in 30 % of the episodes; the others return_to_base (ours)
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
  eps_start: 0.05              # continued from cnn-mission: the behaviour is learned
  eps_end: 0.01
  eps_frames: 300000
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
  init_from: permqn/data/models/cnn-mission.pt
train:
  total_frames: 1600000
  eval_every: 100000
  eval_episodes: 1
  checkpoint_every: 100000
  keep_best: true
logging:
  tensorboard: true
  image_every: 0
  progress: false
