# Figure 11, SAC dataset: as figure11_v_network_td3_dataset.yaml, on a dataset whose behavior policy
# is d3rlpy's SAC instead of TD3 (the same steps, epsilon and collection).
preset: paper
envs: [pendulum]
algorithms:
  - sac
  - {name: sac, options: {use_v_network: false}}
seeds: [0, 1, 2]
dataset:
  behavior: sac
train:
  eval_every: 500
  eval_episodes: 20
report:
  figures: [pendulum_learning_steps]
  tables: [training_time]
results_dir: results/figure11-sac
