# The learned mission agent of issue 10 (docs/missions.md, "The guided mission model"): the
# guide-restricted CNN of configs/dqn-guided.yaml with the mission channels, trained by DAgger
# imitation of Warnsdorff + the safe-return shield (scripts/train_mission_model.sh). The network
# chooses among the guide's moves, the moves of a shortest known path home (home_guide) and the
# dock (at the base only): when to turn home, when to dock and where to explore are its own
# decisions; in evaluation no shield acts for it. The env and missions are configs/dqn-mission2.yaml's.
name: dqn-mission-guided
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
  eval_epsilon: 0.0            # no loop breaker
  threads: 1
  mask_known_obstacles: true   # also masks the dock away from the base
  guide_actions: true          # guide moves, the way home's and the dock (ours; issue 10)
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
