# The quick Pendulum pipeline: a TD3 behavior policy and its epsilon-greedy dataset, SAC and DR-SAC,
# the pendulum-length sweep and the report, in minutes on a 2-core CPU. The same as
#   robustbench gen-data pendulum --preset quick && robustbench train sac --preset quick &&
#   robustbench train drsac --preset quick && robustbench sweep --env pendulum --param length --preset quick &&
#   robustbench report
preset: quick
envs: [pendulum]
algorithms: [sac, drsac]
seeds: [0]
sweeps: [length]
report:
  figures: [pendulum_length]
  tables: [leaderboard, training_time]
