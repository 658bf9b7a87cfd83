# The paper's Pendulum results, Figures 1(a) and 2 in one study: SAC, DR-SAC (delta 0.5), FQI and DDPG
# on the TD3 dataset, swept over length, mass, gravity and Cauchy observation noise; what
# `robustbench reproduce pendulum --seeds 0,1,2` runs. Three training seeds.
preset: paper
envs: [pendulum]
algorithms: [sac, drsac, fqi, ddpg]
seeds: [0, 1, 2]
sweeps: [length, mass, gravity, obs_cauchy]
report:
  figures: [pendulum_length, pendulum_mass, pendulum_gravity, pendulum_obs_cauchy]
  tables: [leaderboard, training_time]
