# Figure 1(b): Cartpole, a uniformly random action taken with probability 0 to 1. SAC, DR-SAC
# (delta 0.75), DDPG, FQI and RFQI (rho 0.75) on the SAC dataset. Three training seeds.
preset: paper
envs: [cartpole]
algorithms: [sac, drsac, ddpg, fqi, rfqi]
seeds: [0, 1, 2]
sweeps: [random_action]
report:
  figures: [cartpole_random_action]
  tables: [leaderboard, cartpole_random_action_curve]
