"""The learner families r3jax ships (:mod:`r3jax.learn.family`), one module each.

* :mod:`.r3`: R^3's family (:mod:`r3jax.learn.r3`): NIW, IW, R3, RWR, AIW,
  RWR-best, R3-age and ``nu=<value>``;
* :mod:`.basis`: R3-basis (:mod:`r3jax.learn.r3_basis`), a family of its own
  because its features (the concatenation of ``feature_maps``) fix the shapes
  of its buffer and gains;
* :mod:`.pg`: the action-based policy gradients PG and AIW-PG
  (:mod:`r3jax.learn.pg`);
* :mod:`.pgpe`: PGPE, IW-PGPE and AIW-PGPE (:mod:`r3jax.learn.pgpe`);
* :mod:`.reps`: episodic REPS, REPS with R^3's reuse (IW-REPS) and with
  ``nu`` by IWCV (AIW-REPS) (:mod:`r3jax.learn.reps`);
* :mod:`.es`: evosax's CMA-ES, SNES and OpenES over the gains, a family
  each (their states differ) (:mod:`r3jax.learn.es`).

The gradient and evolution-strategy families import their learners, and optax
or evosax with them, only when they build a program: a run of R^3's family
alone pays for neither.
"""
