"""The R^3 learning loop: rollouts, the sample-reuse buffer, and ``make_train``."""
