# Fig. 6 over a 4 x 4 grid of the initial exploration sigma_1 and the
# half-width h of P_1 (x ~ U[-h, h], at rest): 16 settings x 20 trials x 3
# scenarios per M, each cell one compiled program. Everything else is
# configs/fig6.yaml; the point (0.2, 0.5) is that config.
experiment: fig6_sweep
kind: iterated
task: plate
seed: 0
trials: 20
episodes: [5, 20]
steps: 20
iterations: 30
gamma: 0.95
folds: 5
nu_grid: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
normalizer: pooled
scenarios: [NIW, IW, R3]
eval_episodes: 300
sigma_floor: 0.001
init_k: [0.0, 0.1]
init_sigma: 0.2
task_params:
  init_low: [-0.5, 0.0]
  init_high: [0.5, 0.0]
sweep:
  init_sigma: [0.1, 0.2, 0.4, 0.8]
  p1_half_width:
    task_params.init_low: [[-0.25, 0.0], [-0.5, 0.0], [-1.0, 0.0], [-2.0, 0.0]]
    task_params.init_high: [[0.25, 0.0], [0.5, 0.0], [1.0, 0.0], [2.0, 0.0]]
