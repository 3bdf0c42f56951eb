# Fig. 9 (Sec. 4): R^3 on the simulated Barrett WAM balancing a ball on a tray.
# Two subsystems, roll (wrist J5) and pitch (elbow J4), each with its own
# linear Gaussian policy on s = (x, xdot, alpha), importance weights,
# regression and nu, acting in the same episodes. nu fixed to 0 (NIW), to 1
# (IW), or chosen by 5-fold IWCV from {0, 0.2, ..., 1} at every iteration (R3).
# The model and its choices are documented in docs/design.md and
# r3jax/tasks/wam.py. Episodes end when the ball leaves the tray (docs/design.md,
# D11): later steps are masked out of the regression and the weights.
experiment: fig9
kind: iterated
task: wam
seed: 0
trials: 10
episodes: [5]              # M = 5 episodes per iteration
steps: 400                 # N = 400 policy steps of 10 ms (4 s)
iterations: 40             # not stated in the paper: enough to see each curve level off
gamma: 0.99
folds: 5                   # K
nu_grid: [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
# "stable" (the paper's) is flat in nu while every fold holds one episode per
# dataset at L = 1; "pooled" self-normalises over all folds' episodes at once.
normalizer: pooled
scenarios: [NIW, IW, R3]
eval_episodes: 10          # Monte Carlo episodes per J(theta_L), common random numbers
sigma_floor: 0.001
init_k: [0.0, 0.1]         # k ~ U[0, 0.1]^3 per subsystem, as in Sec. 4
init_sigma: 0.2            # as in Sec. 4
chunk: 1                   # report progress after every iteration
