# A learned agent that manages its own energy (docs/missions.md, "The mission DQN"): dqn with
#  * the return_to_base mission with the dock action (action 4), over a range of budgets: a budget
#    factor drawn per episode in [0.5, 2.0] x n_free (seeded);
#  * what the network needs to come home: the home_distance plane (the known path home / battery),
#    the home_guide channel (the moves that start the shortest known path home) and the home_spare
#    plane (energy beyond that path and a margin of 2, in units of 64 steps), besides the battery;
#  * the paper's terms with constant weights (the energy-aware weights of Eqs 8-10 make a move cost
#    up to ~2 and a new cell pay ~0.1 at a low battery: they say "stop exploring early", the
#    opposite of covering the most before the walk home), plus the mission terms (ours): a dock
#    bonus (x the battery used), a stranding penalty and potential-based shaping on the energy
#    missing for the way home;
#  * warm start from the shipped cnn-dqn (its exploring layers; the new channels start at 0 and the
#    dock's output row fresh), a short epsilon schedule, a constant learning rate, no trajectory
#    memory (its recalls fire on stagnation, which a trip home is), model selection on generated
#    held-out maps at two missions (return_to_base 1.0 x n_free; recharge 0.5 x n_free per charge).
# One model serves both missions: trained to come home and dock, it ends a return_to_base episode
# by docking, and with recharge the same dock starts a charge and it goes on exploring.
# The shipped cnn-mission is this file's run (700k frames, its best.pt).
base: dqn
name: dqn-mission
env:
  budget_factor: [0.5, 2.0]    # drawn per episode (ours; up to 2.0, not 3.0: more returns per frame)
  return_to_base: true
  dock: true
  obs_home: true
  obs_home_guide: true
reward:
  energy_aware: false          # constant weights (see above)
  constant_weights: [1.0, 0.1, 0.1]
  return_bonus: 5.0            # covered and home
  dock_bonus: 2.0              # x the battery fraction used: a late dock pays, an early one little
  stranded_penalty: 10.0
  home_shaping: 3.0            # -3 per unit of energy missing for the way home (potential-based): more than
                               # a new cell pays (~0.8 + 0.2 guide), so at the point of no return the way
                               # home is the best move (1.0 was not: exploring on until stranded paid more)
memory:
  enabled: false
dqn:
  lr_end: null                 # a constant learning rate
  eps_start: 0.2               # warm start: the exploring part is learned already
  eps_end: 0.02
  replay_ratio: 0.015625       # 1/64 gradient updates per env frame
  eval_missions: [[1.0, 0], [0.5, 20]]   # return_to_base 1.0 x n_free; recharge 0.5 x n_free, 20 charges
  init_from: cnn-dqn           # a shipped model's name, or a path to a .pt checkpoint
                               # (mask_known_obstacles also masks the dock away from the base)
train:
  total_frames: 700000
  eval_every: 100000
  checkpoint_every: 100000
logging:
  image_every: 0
  progress: false
