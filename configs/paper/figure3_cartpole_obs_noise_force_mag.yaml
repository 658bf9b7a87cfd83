# Figure 3: Cartpole, (a) Gaussian noise on the observed state and (b) the force magnitude changed
# (nominal 30). The algorithms and runs of Figure 1(b).
preset: paper
envs: [cartpole]
algorithms: [sac, drsac, ddpg, fqi, rfqi]
seeds: [0, 1, 2]
sweeps: [obs_noise, force_mag]
report:
  figures: [cartpole_obs_noise, cartpole_force_mag]
  tables: [leaderboard]
