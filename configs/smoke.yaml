# A tiny Fig. 6-style sweep that finishes in seconds: for trying the runner.
experiment: smoke
kind: iterated
task: plate
trials: 3
episodes: [5]
steps: 10
iterations: 4
eval_episodes: 20
