# Our best tabular setting so far (see docs/tabular.md: it does NOT yet reach 0.99 coverage).
# frontier_neighbours state, 4 robots sharing the table, normalized Eq 14. Every value is ours.
name: tabular-plus
seed: 0
mode: tabular
env: {map: random, random_height: 16, random_width: 16, obstacle_density: 0.2, budget_factor: 3.0}
replay: {enabled: true, update_weight: normalized}
memory: {enabled: true}
tabular: {state: frontier_neighbours, robots: 4, alpha: 0.2, gamma: 0.98, epsilon_start: 0.3,
          epsilon_end: 0.0, epsilon_decay: 0.7, q_init: 0.0}
train: {episodes: 40, eval_every: 4, eval_episodes: 1}
logging: {image_every: 8}
