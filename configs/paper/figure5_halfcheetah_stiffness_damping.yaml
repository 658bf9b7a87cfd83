# Figure 5: HalfCheetah, the front joints' stiffness and damping and the back joints' stiffness
# raised up to +80%. The algorithms and runs of Figure 1(f).
preset: paper
envs: [halfcheetah]
algorithms: [sac, drsac]
seeds: [0, 1, 2]
sweeps: [front_stiff, front_damping, back_stiff]
report:
  figures: [halfcheetah_front_stiff, halfcheetah_front_damping, halfcheetah_back_stiff]
  tables: [leaderboard]
