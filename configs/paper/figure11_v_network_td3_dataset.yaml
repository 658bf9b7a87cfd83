# Figure 11, TD3 dataset: Pendulum, SAC with and without its V network, the average return of 20
# episodes every 500 gradient steps. With figure11_v_network_sac_dataset.yaml, the other dataset
# of the figure; each goes to its own results directory (a run's name does not hold its dataset).
preset: paper
envs: [pendulum]
algorithms:
  - sac
  - {name: sac, options: {use_v_network: false}}
seeds: [0, 1, 2]
train:
  eval_every: 500
  eval_episodes: 20
report:
  figures: [pendulum_learning_steps]
  tables: [training_time]
results_dir: results/figure11-td3
