# Our tabular setting (ours, not the paper's; see docs/research/tabular.md "Findings"). Trains on ONE fixed map:
# the 16x16 random map drawn from the generator with seed 0 (density 0.2), fixed seeded base; metrics.json is
# the greedy evaluation on that map from that base. frontier_neighbours state (path lengths kept apart up to
# 4, the default), 32 robots sharing the table, normalized Eq 14, the loop guard (tabular.loop_guard), and constant reward
# weights: the battery is not in this state, so the Eqs 8-10 weights make the reward non-stationary for the
# table (late-episode rewards fall as w1 shrinks). Every value here is ours.
name: tabular-plus
seed: 0
mode: tabular
env: {map: random, random_height: 16, random_width: 16, obstacle_density: 0.2, budget_factor: 3.0}
reward: {energy_aware: false}
replay: {enabled: true, update_weight: normalized}
memory: {enabled: true}
tabular: {state: frontier_neighbours, frontier_dist: 4, robots: 32, alpha: 0.1, gamma: 0.98,
          epsilon_start: 0.3, epsilon_end: 0.0, epsilon_decay: 0.7, q_init: 0.0, loop_guard: 0.05}
train: {episodes: 384, eval_every: 64, eval_episodes: 1}
logging: {image_every: 64}
