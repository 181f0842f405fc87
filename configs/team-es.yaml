# The learned team explorer (docs/teams.md#the-learned-team): evolution strategies on whole team
# episodes of generated maps (independent cells and floor plans, 24-64 cells a side), one team size
# of 2, 4 or 8 robots per generation in turn, fitting the window scorer's local block and the team
# weights to the mean makespan ratio. Every value here is ours.
name: team-es
seed: 0
mode: team
env: {map: random, random_height: [24, 64], random_width: [24, 64], obstacle_density: [0.0, 0.3], map_style: mixed,
      budget_factor: 3.0}
team: {robots: [2, 4, 8], teams: 32, generations: 90, population: 8, sigma: 0.3, lr: 0.03, init_from: window-es,
       learn_window: true, holdout_teams: 32, eval_every: 6}
