# Where does the paper's Fig. 4 picture hold? The one-step protocol of Fig. 4
# (one AIW update from D^{L-1} alone, on the plate) over a grid of the two
# settings the paper leaves open or fixes without comment: the half-width h
# of the initial-state distribution P_1 (x ~ U[-h, h], at rest) and the size
# of the perturbation beta ~ U[0, p]^2 between theta_{L-1} and theta_L.
# All 16 points of a cell run as one compiled program, under the same trial
# keys; the heat maps show the best nu by true J and J(best) - J(IW).
experiment: fig4_sensitivity
kind: one_step
task: plate
seed: 0
trials: 20
episodes: [5, 20]          # M, one compiled cell each
steps: 20                  # N
gamma: 0.95
folds: 5                   # K
nu_grid: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
normalizer: pooled
eval_episodes: 1000        # Monte Carlo episodes per true J, common random numbers
sigma_floor: 0.001
target_k: [0.5, 0.5]
target_sigma: 0.2
perturbation: 0.2
sweep:
  p1_half_width:           # one axis: init_low and init_high move together
    task_params.init_low: [[-0.25, 0.0], [-0.5, 0.0], [-1.0, 0.0], [-2.0, 0.0]]
    task_params.init_high: [[0.25, 0.0], [0.5, 0.0], [1.0, 0.0], [2.0, 0.0]]
  perturbation: [0.1, 0.2, 0.5, 1.0]
