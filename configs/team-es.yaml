# The learned team explorer (docs/teams.md#the-learned-team): a random search over the 10 team weights,
# then evolution strategies (in log space) from the best, on whole team episodes of generated maps
# (independent cells and floor plans, 24-64 cells a side; team sizes 2, 4, 8), minimising the mean
# makespan ratio; the local scorer is window-es's. Every value here is ours.
name: team-es
seed: 0
mode: team
env: {map: random, random_height: [24, 64], random_width: [24, 64], obstacle_density: [0.0, 0.3], map_style: mixed,
      budget_factor: 3.0}
team: {robots: [2, 4, 8], teams: 48, generations: 24, population: 8, sigma: 0.3, lr: 0.1, init_from: window-es,
       random_samples: 48, learn_window: false, holdout_teams: 32, eval_every: 5}
