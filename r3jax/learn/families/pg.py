"""The action-based policy gradients (:mod:`r3jax.learn.pg`): PG, on the
newest dataset alone, and AIW-PG, its importance-weighted reuse of the whole
buffer with ``nu`` by IWCV. Both follow an optax optimiser, the config's
``optimizer`` (shared with PGPE's family, :mod:`.pgpe`).
"""

import functools
import math
import reprlib
import warnings

import numpy as np

from r3jax.learn.family import (
    FLOAT,
    Family,
    Key,
    Reported,
    Scenario,
    fold_split_key,
    loop_hyperparams,
)

#: ``optimizer`` when the config does not say.
DEFAULT_OPTIMIZER = {"name": "adam", "learning_rate": 0.05}
OPTIMIZER_KEYS = tuple(DEFAULT_OPTIMIZER)

OPTIMIZER = Key(
    "optimizer",
    dict,
    DEFAULT_OPTIMIZER,
    "the gradient learners' optax optimiser: name (any optax optimiser taking a "
    "learning_rate that they can drive, e.g. adam or sgd) and learning_rate "
    "(positive; traced: sweep it as optimizer.learning_rate).",
    traced_entries=("learning_rate",),
)


def optimizer_settings(config) -> tuple[str, float]:
    """``(name, learning_rate)`` of ``config.optimizer``, defaults filled in."""
    merged = {**DEFAULT_OPTIMIZER, **config.optimizer}
    return merged["name"], float(merged["learning_rate"])


def optimizer_factory(name: str):
    """The optax factory called ``name`` if the gradient learners can drive it
    (:func:`optimizer_problem`), else ``None`` (``optax.adam``, ...)."""
    if optimizer_problem(name) is not None:
        return None
    import optax

    with warnings.catch_warnings():  # a deprecated alias warns when looked up
        warnings.simplefilter("ignore")
        return getattr(optax, name)


NOT_AN_OPTIMIZER = "is not an optax optimiser taking a learning_rate"
#: The parameters an optimiser is tried on: PG's, a vector of gains and a
#: scalar log-scale (PGPE's are two vectors).
_PROBE_PARAMETERS = {"k": (2,), "log_sigma": ()}


@functools.cache
def optimizer_problem(name: str) -> str | None:
    """Why the gradient learners cannot drive the optax optimiser ``name``
    (the end of a sentence that starts with the name), or ``None`` if they
    can.

    They build it as ``optax.inject_hyperparams(factory)(learning_rate=rate)``
    with a traced rate (:func:`r3jax.learn.gradient.transformation`), ``init``
    it on their parameters and call ``update(gradient, state, params)``, with
    nothing more, inside ``jit``, carrying the state through ``lax.scan``. So
    the factory must take a ``learning_rate`` and need nothing else, and on
    parameters shaped like PG's (a vector and a scalar) one ``update`` must
    return updates shaped as the parameters and a state with the structure,
    shapes and dtypes of ``init``'s. That is what is tried, once per name,
    under :func:`jax.eval_shape`, which compiles nothing and does not start
    JAX's backend: an optimiser that needs more (``lbfgs``'s value and value
    function, ``dpsgd``'s clipping settings and per-example gradients) fails
    here, whatever its name.
    """
    import inspect

    import jax
    import jax.numpy as jnp
    import optax

    from r3jax._importing import described
    from r3jax.learn.gradient import transformation

    with warnings.catch_warnings():  # a deprecated alias warns when looked up
        warnings.simplefilter("ignore")
        public = name.isidentifier() and not name.startswith("_")
        factory = getattr(optax, name, None) if public else None
    try:
        parameters = inspect.signature(factory).parameters if callable(factory) else {}
    except (TypeError, ValueError):
        parameters = {}
    if "learning_rate" not in parameters:
        return NOT_AN_OPTIMIZER
    stage = ["init(params)"]  # what the learners' call was doing when it failed

    def one_step(learning_rate):
        tx = transformation(factory, learning_rate)
        params = {key: jnp.zeros(shape) for key, shape in _PROBE_PARAMETERS.items()}
        state = tx.init(params)
        stage[0] = "update(updates, state, params)"
        updates, new_state = tx.update(params, state, params)
        return params, updates, state, new_state

    try:
        with warnings.catch_warnings():  # the run itself warns, if it must
            warnings.simplefilter("ignore")
            rate = jax.ShapeDtypeStruct((), jnp.float32)
            params, updates, state, new_state = jax.eval_shape(one_step, rate)
    except Exception as error:  # noqa: BLE001  (whatever it raises, it cannot run)
        return f"cannot be driven by the gradient learners: {stage[0]} raised " + (
            described(error)
        )

    def layout(tree, dtypes=True):
        leaves = [(x.shape, x.dtype if dtypes else None) for x in jax.tree.leaves(tree)]
        return jax.tree.structure(tree), leaves

    if layout(updates, dtypes=False) != layout(params, dtypes=False):
        return (
            "cannot be driven by the gradient learners: its update returns "
            "updates not shaped as the parameters"
        )
    if layout(new_state) != layout(state):
        return (
            "cannot be driven by the gradient learners: its update changes the "
            "structure, shapes or dtypes of its state, which lax.scan carries"
        )
    return None


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def validate_optimizer(config, fail, directory) -> None:
    """``optimizer`` names an optax optimiser with a ``learning_rate`` and
    gives it a positive one, finite in float32."""
    optimizer = config.optimizer
    unknown = [key for key in optimizer if key not in OPTIMIZER_KEYS]
    if unknown:
        fail(
            f"optimizer.{unknown[0]}",
            f"unknown key (known: {', '.join(OPTIMIZER_KEYS)})",
        )
    name = optimizer.get("name", DEFAULT_OPTIMIZER["name"])
    # The default is known to be one; checking it would import optax into
    # every run, though only gradient learners use an optimiser.
    if name != DEFAULT_OPTIMIZER["name"]:
        problem = optimizer_problem(name) if isinstance(name, str) else NOT_AN_OPTIMIZER
        if problem is not None:
            fail(
                "optimizer.name",
                f"{reprlib.repr(name)} {problem} (e.g. adam, sgd, adamw, rmsprop)",
            )
    rate = optimizer.get("learning_rate", DEFAULT_OPTIMIZER["learning_rate"])
    if not _is_number(rate):
        fail("optimizer.learning_rate", f"must be a number, got {rate!r}")
    with np.errstate(over="ignore"):
        finite = math.isfinite(rate) and np.isfinite(np.float32(rate))
    if not finite:
        fail(
            "optimizer.learning_rate",
            f"must be a finite number (float32), got {rate!r}",
        )
    if not np.float32(rate) > 0:
        fail(
            "optimizer.learning_rate",
            f"must be positive (and nonzero in float32), got {rate}",
        )


def gradient_hyperparams(config, task, task_params, scenario: Scenario):
    """PG and PGPE without reuse learn from ``D^L`` alone
    (:class:`r3jax.learn.pg.PGHyperparams`)."""
    from r3jax.learn import pg

    _, learning_rate = optimizer_settings(config)
    return pg.pg_hyperparams(
        task,
        **loop_hyperparams(config, task_params, scenario),
        **{"reuse": True, **scenario.resolved(config)},
        learning_rate=learning_rate,
    )


def optimizer(config):
    """The config's optax factory."""
    return optimizer_factory(optimizer_settings(config)[0])


def fold_memory(names: tuple[str, ...]):
    """A gradient family's ``memory``: its IWCV over the buffer holds ``[G,
    K, C]`` training masks and weights per scenario (of ``names``) and
    subsystem."""

    def memory(config, task, trials, runs, capacity) -> dict[str, float]:
        own = sum(name in names for name in config.scenarios)
        size = own * trials * len(config.nu_grid) * config.folds * capacity
        key = fold_split_key(config.folds, capacity, "iterations")
        return {key: size * task.num_subsystems * FLOAT * 2}

    return memory


#: What both gradient families report beyond the loop's fields.
GRADIENT_REPORTS = (
    Reported(
        "nu",
        "the flattening nu of the step",
        summary="nu_chosen_by_scenario",
        selecting_only=True,
    ),
    Reported("ess", "effective sample size of the flattened weights w^nu"),
    Reported("grad_norm", "norm of the gradient"),
)


def _pg_improver(config, static):
    from r3jax.learn import pg

    return pg.pg_improver(static, optimizer(config))


SCENARIOS = (
    Scenario(
        "PG",
        0.0,
        {"reuse": False},
        dict(color="tab:pink", marker="+", linestyle="--", label="PG (no reuse)"),
    ),
    Scenario(
        "AIW-PG",
        None,
        style=dict(color="tab:pink", marker="P", label=r"AIW-PG ($\nu$ by IWCV)"),
    ),
)

FAMILY = Family(
    name="pg",
    scenarios=SCENARIOS,
    improver=_pg_improver,
    hyperparams=gradient_hyperparams,
    keys=(OPTIMIZER,),
    reports=GRADIENT_REPORTS,
    validate=validate_optimizer,
    memory=fold_memory(tuple(s.name for s in SCENARIOS)),
)
