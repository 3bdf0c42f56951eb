"""r3jax: Reward-weighted Regression with sample Reuse (R^3) in JAX.

Hachiya, Peters and Sugiyama, "Efficient Sample Reuse in EM-based Policy
Search", ECML PKDD 2009. The public API:

* estimators (Secs. 2-3): :func:`aiw_fit` (Eq. (7)), :func:`stratified_folds`
  and :func:`iwcv_scores` (Sec. 3.2), :func:`expected_return` (Monte Carlo J
  under common random numbers), :class:`GaussianPolicy` (Eq. (4));
* tasks: :class:`Plate` (Sec. 3.3) and :class:`Wam` (Sec. 4; imported on first
  use, since it loads MuJoCo and MJX);
* the learning loop: :class:`R3Config`, :func:`hyperparams`, :func:`make_r3`
  and :func:`make_train`.

For writing a task or an improver, the submodules are the namespace:
:mod:`r3jax.tasks` (the protocol, ``make``, ``register``), :mod:`r3jax.learn`
(``make_loop``, ``Improver``, ``Buffer``, ``r3_improver``) and
:mod:`r3jax.core` (``fit_from_stats``, ``iwcv_scores_from_stats``,
``select_nu``, ``episode_stats``, ...).
"""

from r3jax._xla import (
    ensure_cpu_flags,
    prefer_fast_cpu_compiles,
    quiet_cpu_cache_warnings,
)

# Before JAX loads: these settings are read when its backend starts.
quiet_cpu_cache_warnings()
ensure_cpu_flags()
prefer_fast_cpu_compiles()

from r3jax import core, learn, tasks  # noqa: E402
from r3jax.core.aiw import aiw_fit  # noqa: E402
from r3jax.core.iwcv import iwcv_scores, stratified_folds  # noqa: E402
from r3jax.core.policy import GaussianPolicy  # noqa: E402
from r3jax.learn.r3 import R3Config, hyperparams, make_r3, make_train  # noqa: E402
from r3jax.learn.rollout import expected_return  # noqa: E402
from r3jax.tasks.plate import Plate  # noqa: E402

__all__ = [
    "core",
    "learn",
    "tasks",
    "aiw_fit",
    "stratified_folds",
    "iwcv_scores",
    "expected_return",
    "GaussianPolicy",
    "Plate",
    "Wam",
    "R3Config",
    "hyperparams",
    "make_r3",
    "make_train",
]


def __getattr__(name):
    if name == "Wam":
        from r3jax.tasks.wam import Wam

        return Wam
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
