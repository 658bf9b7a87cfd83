# Figure 8: Pendulum, the pendulum's mass changed, DR-SAC with VAE latent dimensions 1, 5 (the
# preset's), 10, 20 and 50 against SAC.
preset: paper
envs: [pendulum]
algorithms:
  - sac
  - drsac
  - {name: drsac, options: {latent_dim: 1}}
  - {name: drsac, options: {latent_dim: 10}}
  - {name: drsac, options: {latent_dim: 20}}
  - {name: drsac, options: {latent_dim: 50}}
seeds: [0, 1, 2]
sweeps: [mass]
report:
  figures: [pendulum_mass]
  tables: [leaderboard]
