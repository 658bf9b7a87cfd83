# Table 5 and Figure 6: Pendulum, SAC and DR-SAC (10k policy steps) against DR-SAC-Accurate (8k), the
# KL dual solved per (s, a) with no dual network; their training time and their robustness to length,
# mass and gravity. DR-SAC-Accurate is about 50 times slower than DR-SAC.
preset: paper
envs: [pendulum]
algorithms: [sac, drsac, drsac-accurate]
seeds: [0, 1, 2]
sweeps: [length, mass, gravity]
report:
  figures: [pendulum_length, pendulum_mass, pendulum_gravity]
  tables: [functional_vs_accurate, training_time]
