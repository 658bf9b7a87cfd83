# Figure 1(e) and Table 4: Reacher, the damping of both joints set to 1..7 (absolute values; nominal
# 1). The curve table holds each point's std (Table 4). The algorithms and runs of Figure 1(d).
preset: paper
envs: [reacher]
algorithms: [sac, drsac, fqi, cql, rfqi]
seeds: [0, 1, 2]
sweeps:
  - param: joint_damping
    levels: [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
report:
  figures: [reacher_joint_damping]
  tables: [leaderboard, reacher_joint_damping_curve]
