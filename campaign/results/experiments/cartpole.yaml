# The experiment as `robustbench run` ran it: the file with its overrides, every key explicit.
# `resolved` records what each env's preset gave; running this file resolves it anew.
name: cartpole
preset: paper
envs: [cartpole]
algorithms: [sac]
deltas: null
seeds: [0, 1, 2, 3, 4]
options:
  sac: {train_precision: float32}
  drsac: {train_precision: float32}
dataset: {preset: null, protocol: null, behavior: null, behavior_steps: null, samples: null, epsilon: null, seed: 0,
  checkpoint_every: null, behavior_engine: null}
train:
  steps: null
  eval_every: null
  eval_episodes: null
  timeouts_as_terminals: null
  checkpoint_every: 1000
  keep_checkpoints: false
  logger: [csv]
sweeps:
- {param: random_action, levels: null, envs: null, episodes: null, select: final}
- {param: obs_noise, levels: null, envs: null, episodes: null, select: final}
- {param: force_mag, levels: null, envs: null, episodes: null, select: final}
episodes: null
executor: {name: local, workers: null, address: null}
report:
  enabled: true
  figures: [cartpole_random_action, cartpole_obs_noise, cartpole_force_mag]
  tables: [leaderboard, cartpole_random_action_curve, training_time]
  output: null
data_dir: campaign/datasets
results_dir: campaign/results
resolved:
  cartpole:
    dataset: {preset: paper, behavior: sac, behavior_steps: 500000, samples: 1000000, epsilon: 0.5, protocol: authors,
      seed: 0, path: campaign/datasets/cartpole/sac500000_eps0.5_n1000000_seed0_authors}
    runs:
    - algo: sac
      options: {train_precision: float32}
      delta: null
      seed: 0
      steps: 8000
      gradient_steps: 8000
      timeouts_as_terminals: true
      path: campaign/results/runs/cartpole/sac_train_precision=float32_seed0
    - algo: sac
      options: {train_precision: float32}
      delta: null
      seed: 1
      steps: 8000
      gradient_steps: 8000
      timeouts_as_terminals: true
      path: campaign/results/runs/cartpole/sac_train_precision=float32_seed1
    - algo: sac
      options: {train_precision: float32}
      delta: null
      seed: 2
      steps: 8000
      gradient_steps: 8000
      timeouts_as_terminals: true
      path: campaign/results/runs/cartpole/sac_train_precision=float32_seed2
    - algo: sac
      options: {train_precision: float32}
      delta: null
      seed: 3
      steps: 8000
      gradient_steps: 8000
      timeouts_as_terminals: true
      path: campaign/results/runs/cartpole/sac_train_precision=float32_seed3
    - algo: sac
      options: {train_precision: float32}
      delta: null
      seed: 4
      steps: 8000
      gradient_steps: 8000
      timeouts_as_terminals: true
      path: campaign/results/runs/cartpole/sac_train_precision=float32_seed4
    sweeps:
    - param: random_action
      levels: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
      episodes: 50
    - param: obs_noise
      levels: [0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5]
      episodes: 50
    - param: force_mag
      levels: [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
      episodes: 50
