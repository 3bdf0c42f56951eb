# Fig. 6 (Sec. 3.3): R^3 over RWR iterations on the ball-on-plate task, with
# nu fixed to 0 (NIW), fixed to 1 (IW), or chosen by 5-fold IWCV at every
# iteration (R3). Every iteration reuses all earlier episodes. The three
# scenarios of a trial share its initial policy, initial states and noise.
experiment: fig6
kind: iterated
task: plate
seed: 0
trials: 20
episodes: [5, 20]          # M, one compiled cell each
steps: 20                  # N
iterations: 30             # not stated in the paper
gamma: 0.95
folds: 5                   # K
nu_grid: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
# "stable" (the paper's) is flat in nu while a fold holds one episode per
# dataset at L = 1; "pooled" self-normalises over all folds' episodes at once.
normalizer: pooled
scenarios: [NIW, IW, R3]
eval_episodes: 300         # Monte Carlo episodes per J(theta_L), common random numbers
sigma_floor: 0.001
init_k: [0.0, 0.1]         # random initial policy: k ~ U[0, 0.1]^2 (as in Sec. 4)
init_sigma: 0.2
task_params:               # P_1, not stated in the paper: x ~ U[-0.5, 0.5], at rest
  init_low: [-0.5, 0.0]
  init_high: [0.5, 0.0]
