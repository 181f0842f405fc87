# Paper-fidelity tabular PERM-QN (Algorithm 1): position state, one robot, literal equations
# (Eq 2 literal, Eq 4 paid every step, Eq 14 with the literal P_i). Every value here is ours:
# the paper's parameter tables are not in the text.
name: tabular
seed: 0
mode: tabular
env: {map: random, random_height: 16, random_width: 16, obstacle_density: 0.2, budget_factor: 3.0}
replay: {enabled: true, capacity: 10000, n_step: 5, gamma: 0.9, batch_size: 32, update_weight: probability}
memory: {enabled: true}
tabular: {state: position, robots: 1, alpha: 0.1, gamma: 0.9, epsilon_start: 1.0, epsilon_end: 0.05,
          epsilon_decay: 0.97, q_init: 0.0}
train: {episodes: 100, eval_every: 10, eval_episodes: 1}
logging: {image_every: 20}
