# Figure 1(d): Reacher, Gaussian noise on the observed state (dimensions 4-9; the first four,
# trigonometric values, are kept). SAC, DR-SAC (delta 0.2), FQI, CQL and RFQI (rho 0.2) on the TD3
# dataset. Three training seeds.
preset: paper
envs: [reacher]
algorithms: [sac, drsac, fqi, cql, rfqi]
seeds: [0, 1, 2]
sweeps: [obs_noise]
report:
  figures: [reacher_obs_noise]
  tables: [leaderboard, reacher_obs_noise_curve]
