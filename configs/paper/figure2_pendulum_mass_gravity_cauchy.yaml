# Figure 2: Pendulum, (a) mass, (b) gravity changed and (c) Cauchy noise on the observed state. The
# algorithms and runs of Figure 1(a).
preset: paper
envs: [pendulum]
algorithms: [sac, drsac, fqi, ddpg]
seeds: [0, 1, 2]
sweeps: [mass, gravity, obs_cauchy]
report:
  figures: [pendulum_mass, pendulum_gravity, pendulum_obs_cauchy]
  tables: [leaderboard]
