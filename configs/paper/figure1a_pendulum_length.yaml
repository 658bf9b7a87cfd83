# Figure 1(a): Pendulum, the pendulum's length changed. SAC, DR-SAC (delta 0.5), FQI and DDPG on the
# TD3 dataset (RFQI is left out, as in the paper); 50 episodes per level. Three training seeds.
preset: paper
envs: [pendulum]
algorithms: [sac, drsac, fqi, ddpg]
seeds: [0, 1, 2]
sweeps:
  - param: length
    levels: [1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6]
report:
  figures: [pendulum_length]
  tables: [leaderboard, pendulum_length_curve]
