# A user's own task through the runner: the plate of Sec. 3.3 with edges,
# off which the ball falls and the episode ends (experiments/finite_plate.py,
# imported by path). R3 against NIW, IW and plain RWR without sample reuse.
experiment: finite_plate
kind: iterated
task: experiments.finite_plate:FinitePlate
task_params:
  half_length: 0.6         # [m]: the ball leaves the plate beyond this
trials: 20
episodes: [5]
steps: 20
iterations: 30
gamma: 0.95
folds: 5
nu_grid: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
normalizer: pooled
scenarios: [NIW, IW, R3, RWR]
eval_episodes: 300
init_k: [0.0, 0.1]
init_sigma: 0.2
