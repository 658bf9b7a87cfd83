# Figure 9: Pendulum, DR-SAC with a diffusion model and a normalizing flow in place of the VAE,
# against DR-SAC (VAE) and SAC, under the three Pendulum parameter changes.
preset: paper
envs: [pendulum]
algorithms:
  - sac
  - drsac
  - {name: drsac, options: {generative_model: diffusion}}
  - {name: drsac, options: {generative_model: flow}}
seeds: [0, 1, 2]
sweeps: [length, mass, gravity]
report:
  figures: [pendulum_length, pendulum_mass, pendulum_gravity]
  tables: [leaderboard, training_time]
