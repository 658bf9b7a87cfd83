# Figure 1(f): HalfCheetah, the damping of the back joints (bthigh, bshin, bfoot) raised up to +80%.
# SAC and DR-SAC (delta 0.2) only, as in the paper, on the TD3 dataset. Three training seeds.
preset: paper
envs: [halfcheetah]
algorithms: [sac, drsac]
seeds: [0, 1, 2]
sweeps: [back_damping]
report:
  figures: [halfcheetah_back_damping]
  tables: [leaderboard, halfcheetah_back_damping_curve]
