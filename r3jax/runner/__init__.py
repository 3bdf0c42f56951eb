"""The sweep runner: YAML configs, experiments, run directories and plots.

``r3jax run CONFIG.yaml`` (:mod:`r3jax.runner.cli`) and :func:`r3jax.run`
(:mod:`r3jax.runner.api`) go through the stages of :mod:`r3jax.runner.stages`:
the config is loaded into a frozen, typed dataclass (:mod:`r3jax.runner.config`,
reading the untrusted YAML through :mod:`r3jax.runner.safe_yaml`) of its
experiment kind (:mod:`r3jax.runner.kind`; the built-in ones in
:mod:`r3jax.runner.kinds`), every cell runs as compiled programs
(:mod:`r3jax.runner.cells`, :mod:`r3jax.runner.programs`), and the run
directory is written (:mod:`r3jax.runner.store`, locked by
:mod:`r3jax.runner.lock`; :mod:`r3jax.runner.summary`,
:mod:`r3jax.runner.plots`, :mod:`r3jax.runner.metrics`).
"""
