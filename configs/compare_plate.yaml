# Sample-reuse methods head to head on the plate (Sec. 3.3): R3 against NIW,
# IW, plain RWR without reuse, PoWER's reuse heuristic (RWR on the best_n
# episodes of largest return) and a flattening per dataset (R3-age), all in
# one program per M under common random numbers. Fig. 6's settings otherwise.
experiment: compare_plate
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
scenarios: [NIW, IW, R3, RWR, RWR-best, R3-age]
best_n: 10                 # PoWER-style: the 10 best buffered episodes
age_decay_grid: [0.5, 0.75, 1.0]
eval_episodes: 300
sigma_floor: 0.001
init_k: [0.0, 0.1]
init_sigma: 0.2
task_params:
  init_low: [-0.5, 0.0]
  init_high: [0.5, 0.0]
