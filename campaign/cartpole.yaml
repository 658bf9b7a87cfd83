# Cartpole at paper scale: Figure 1(b) (random action) and Figure 3 (observation noise, force_mag).
# SAC and DR-SAC over five training seeds, DDPG and RFQI over three. FQI is not in it yet: at the
# authors' 100 candidate actions it costs about 10 h a seed on a 2-core CPU.
name: cartpole
preset: paper
envs: [cartpole]
seeds: [0, 1, 2, 3, 4]
# fp32 on every CPU kind a piece may run on ("auto" would train in bf16 where the CPU has AMX)
options:
  sac: {train_precision: float32}
  drsac: {train_precision: float32}
algorithms:
  - sac
  - drsac
  - {name: ddpg, seeds: [0, 1, 2]}
  - {name: rfqi, seeds: [0, 1, 2]}
sweeps: [random_action, obs_noise, force_mag]
report:
  figures: [cartpole_random_action, cartpole_obs_noise, cartpole_force_mag]
  tables: [leaderboard, cartpole_random_action_curve, training_time]
data_dir: campaign/datasets
results_dir: campaign/results
