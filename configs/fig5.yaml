# Fig. 5 (Sec. 3.3): the one-step setting of Fig. 4 for a range of M: the true
# expected return of NIW (nu = 0), IW (nu = 1) and AIW+IWCV (nu chosen per
# trial by 5-fold IWCV from the grid). The paper does not give its M grid.
# theta_L, theta_{L-1} as in Fig. 4.
experiment: fig5
kind: one_step
task: plate
seed: 0
trials: 20
episodes: [5, 10, 20, 30, 40, 50]   # M, one compiled cell each
steps: 20                  # N
gamma: 0.95
folds: 5                   # K
nu_grid: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
# The paper's "stable" normaliser is flat in nu with M = K = 5 (one validation
# episode per fold); "pooled" self-normalises over all folds at once. All three
# normalisers are computed and stored; this one is plotted and summarised.
normalizer: pooled
eval_episodes: 1000        # Monte Carlo episodes per true J, common random numbers
sigma_floor: 0.001
target_k: [0.5, 0.5]
target_sigma: 0.2
perturbation: 0.2
task_params:               # P_1, not stated in the paper: x ~ U[-0.5, 0.5], at rest
  init_low: [-0.5, 0.0]
  init_high: [0.5, 0.0]
