# Figure 4: LunarLander, the wind power raised from 0 (no wind). The algorithms and runs of Figure 1(c).
preset: paper
envs: [lunarlander]
algorithms: [sac, drsac, cql, fqi, rfqi]
seeds: [0, 1, 2]
sweeps: [wind_power]
report:
  figures: [lunarlander_wind_power]
  tables: [leaderboard]
