# Table 1: training time (minutes) of SAC, DR-SAC, FQI and RFQI on Cartpole, LunarLander and
# Reacher; on this machine, not the paper's GTX 1080 Ti. The runs are those of Figures 1(b)-(e).
preset: paper
envs: [cartpole, lunarlander, reacher]
algorithms: [sac, drsac, fqi, rfqi]
seeds: [0, 1, 2]
report:
  tables: [training_time]
