# Figure 1(c): LunarLander, the main and side engine power changed together (-30% to +30%). SAC,
# DR-SAC (delta 0.25), CQL, FQI and RFQI (rho 0.25) on the TD3 dataset. Three training seeds.
preset: paper
envs: [lunarlander]
algorithms: [sac, drsac, cql, fqi, rfqi]
seeds: [0, 1, 2]
sweeps:
  - param: engine_power
    levels: [0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3]
report:
  figures: [lunarlander_engine_power]
  tables: [leaderboard, lunarlander_engine_power_curve]
