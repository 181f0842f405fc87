# Weights of the learned team explorer for large teams (docs/teams.md#the-learned-team): ES over the
# 8 team weights at K = 16 only, lengths in units of one robot's share (team.units: share), on maps
# whose sides grow with the team (team.grow_maps: 48-128 cells a side at K = 16). The checkpoint
# extends team.extend: its weights for teams of fewer than team.extend_from robots, this run's from
# there up, and its search starts from team.extend's weights for K = 12, read in share units (on
# these maps at K = 16 one robot's share is about 22 cells a side, where share units equal cells).
# Every value here is ours.
name: team-es-large
seed: 0
mode: team
env: {map: random, random_height: [24, 64], random_width: [24, 64], obstacle_density: [0.0, 0.3], map_style: mixed,
      budget_factor: 3.0}
team: {robots: [16], teams: 48, generations: 8, population: 8, sigma: 0.3, lr: 0.1, init_from: window-es,
       random_samples: 0, learn_window: false, holdout_teams: 24, eval_every: 2, units: share, grow_maps: true,
       extend: team-es, extend_from: 12}
