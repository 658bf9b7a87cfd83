# Figure 10: Cartpole, DR-SAC with a diffusion model and a normalizing flow in place of the VAE,
# against DR-SAC (VAE) and SAC, under the perturbations of Figures 1(b) and 3.
preset: paper
envs: [cartpole]
algorithms:
  - sac
  - drsac
  - {name: drsac, options: {generative_model: diffusion}}
  - {name: drsac, options: {generative_model: flow}}
seeds: [0, 1, 2]
sweeps: [random_action, obs_noise, force_mag]
report:
  figures: [cartpole_random_action, cartpole_obs_noise, cartpole_force_mag]
  tables: [leaderboard, training_time]
