# Figure 7: Reacher, the average return of 20 episodes against training time, every 2,500 gradient
# steps. These runs evaluate during training, which the runs of Figures 1(d) and 1(e) do not, so they
# go to their own results directory (train refuses to mix the two under one run name).
preset: paper
envs: [reacher]
algorithms: [sac, drsac, fqi, rfqi]
seeds: [0, 1, 2]
train:
  eval_every: 2500
  eval_episodes: 20
report:
  figures: [reacher_learning_wallclock, reacher_learning_steps]
  tables: [training_time]
results_dir: results/figure7
