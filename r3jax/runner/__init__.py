"""The sweep runner: YAML configs, experiments, run directories and plots.

``r3jax run CONFIG.yaml`` (see :mod:`r3jax.runner.cli`) loads a config into a
frozen, typed dataclass (:mod:`r3jax.runner.config`), runs every cell of the
experiment it names as one compiled program (:mod:`r3jax.runner.experiments`),
and writes the run directory (:mod:`r3jax.runner.store`, :mod:`r3jax.runner.plots`).
"""
