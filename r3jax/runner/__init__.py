"""The sweep runner: YAML configs, experiments, run directories and plots.

``r3jax run CONFIG.yaml`` (see :mod:`r3jax.runner.cli`) loads a config into a
frozen, typed dataclass (:mod:`r3jax.runner.config`, reading the untrusted
YAML through :mod:`r3jax.runner.safe_yaml`), runs every cell of the
experiment it names as one compiled program (:mod:`r3jax.runner.experiments`),
and writes the run directory (:mod:`r3jax.runner.store`, locked by
:mod:`r3jax.runner.lock`; :mod:`r3jax.runner.plots`).
"""
