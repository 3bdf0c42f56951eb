"""The learning loop: rollouts, the sample-reuse buffer, and the improvers.

:func:`make_loop` runs any :class:`Improver` (collection, buffer and Monte
Carlo evaluation are shared); :func:`r3_improver` is R^3's (AIW + IWCV, and
plain RWR with ``reuse`` off), and :func:`make_r3` / :func:`make_train` build
its loop; :func:`r3_basis_improver` and :func:`make_r3_basis` are R^3-basis,
where IWCV also chooses the feature map among those of
:func:`r3jax.core.features.concatenate` (:mod:`r3jax.learn.r3_basis`). See
:mod:`r3jax.learn.loop` for how to write an improver;
:func:`make_scenario_loop` runs every scenario of a learner as one program,
as the runner does.

:mod:`r3jax.learn.pg` is an improver with an optax state, PG and AIW-PG
(REINFORCE from sufficient statistics, ``nu`` by IWCV), and
:mod:`r3jax.learn.pgpe` its parameter-space sibling, PGPE, IW-PGPE and
AIW-PGPE (gains drawn per episode, the variance-optimal baseline); both use
:mod:`r3jax.learn.gradient`. Import them by name, since they load optax.

What every learner shares is :mod:`r3jax.learn.base`'s: the static
:class:`LearnerConfig` (R^3's :class:`R3Config`, the same class) and the
traced :class:`LearnerHyperparams`, whose fields begin every learner's
hyper-parameters.
"""

from r3jax.learn.base import LearnerConfig, LearnerHyperparams
from r3jax.learn.buffer import Buffer
from r3jax.learn.loop import (
    Improver,
    Loop,
    Metrics,
    ScenarioLoop,
    TrainState,
    make_loop,
    make_scenario_loop,
    record_dataset,
    summarise_dataset,
)
from r3jax.learn.r3 import (
    Hyperparams,
    R3Config,
    R3Info,
    hyperparams,
    make_r3,
    make_train,
    r3_improver,
)
from r3jax.learn.r3_basis import (
    R3BasisInfo,
    basis_hyperparams,
    initial_gain_bounds,
    make_r3_basis,
    r3_basis_improver,
)
from r3jax.learn.rollout import Episodes, collect, expected_return

__all__ = [
    "Buffer",
    "Episodes",
    "Hyperparams",
    "Improver",
    "LearnerConfig",
    "LearnerHyperparams",
    "Loop",
    "Metrics",
    "R3BasisInfo",
    "R3Config",
    "R3Info",
    "ScenarioLoop",
    "TrainState",
    "collect",
    "basis_hyperparams",
    "expected_return",
    "hyperparams",
    "initial_gain_bounds",
    "make_loop",
    "make_r3",
    "make_r3_basis",
    "make_scenario_loop",
    "make_train",
    "r3_basis_improver",
    "r3_improver",
    "record_dataset",
    "summarise_dataset",
]
