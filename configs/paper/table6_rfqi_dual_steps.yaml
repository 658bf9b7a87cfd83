# Table 6: LunarLander, RFQI with 5, 10, 100 and 1000 (its default) dual gradient steps per update
# against DR-SAC's 5: training time and the return on the unperturbed env.
preset: paper
envs: [lunarlander]
algorithms:
  - drsac
  - {name: rfqi, options: {dual_steps: 5}}
  - {name: rfqi, options: {dual_steps: 10}}
  - {name: rfqi, options: {dual_steps: 100}}
  - rfqi
seeds: [0, 1, 2]
report:
  tables: [rfqi_dual_steps, training_time]
