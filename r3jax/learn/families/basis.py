"""R3-basis's family (:mod:`r3jax.learn.r3_basis`): R^3 that chooses, by
IWCV, the feature map of its policy as well as ``nu``, among the config's
``feature_maps``, whose concatenation fixes its program's shapes."""

from r3jax.core import features
from r3jax.learn import r3_basis
from r3jax.learn.family import (
    FLOAT,
    Family,
    Key,
    Reported,
    Scenario,
    learner_config,
    loop_hyperparams,
)

#: The feature maps R3-basis chooses among when the config does not say.
DEFAULT_FEATURE_MAPS = ("linear", "linear+bias", "quadratic", "rbf")

KEYS = (
    Key(
        "feature_maps",
        tuple[str, ...],
        DEFAULT_FEATURE_MAPS,
        "the candidates of R3-basis, names of r3jax.core.features (linear, "
        "linear+bias, quadratic, rbf, or package.module:name); the first is "
        "the initial policy's. The names and the paths' syntax are checked "
        "always; a path's module is imported only when R3-basis runs.",
    ),
)


def basis(config, task):
    """R3-basis's concatenated features and each map's columns."""
    return features.concatenate(config.feature_maps, task.obs_dim, task.num_subsystems)


def hyperparams(config, task, task_params, scenario: Scenario):
    """The first feature map's gains start in ``init_k``, the others' at 0."""
    return r3_basis.basis_hyperparams(
        task, basis(config, task)[1], **loop_hyperparams(config, task_params, scenario)
    )


def runs(config) -> bool:
    return "R3-basis" in config.scenarios


def validate(config, fail, directory) -> None:
    """At least one candidate, no repeats, each a registered name or a
    well-formed ``package.module:name``, whether R3-basis runs or not. The
    user's modules are imported only when it runs: a config may keep its
    maps while ``--set scenarios=...`` leaves R3-basis out, and importing
    code that the run never calls would only run its side effects (and fail
    on its errors)."""
    maps = config.feature_maps
    if not maps:
        fail("feature_maps", "must name at least one feature map")
    if len(set(maps)) != len(maps):
        fail("feature_maps", f"names repeat: {list(maps)}")
    for name in maps:
        try:
            if runs(config):
                features.make(name, directory)
            else:
                features.check_name(name)
        except ValueError as error:
            fail("feature_maps", str(error))


def check(config, task, fail) -> None:
    """Its feature maps must map the task's observations to ``[A, b]``."""
    try:
        basis(config, task)
    except (ValueError, TypeError) as error:
        fail("feature_maps", str(error))


def memory(config, task, trials: int, runs: int, capacity: int) -> dict[str, float]:
    """What R^3-basis holds beyond R^3, in all its ``trials`` (sweep points
    included), for its buffer of ``capacity`` ``C``.

    Its features are the concatenation of ``feature_maps``, ``B = sum_m b_m``
    wide, and ``b_m`` grows fast with the task's ``d`` (``rbf``'s is ``3^d``,
    ``quadratic``'s ``d + d(d+1)/2``): ``B = 769`` for ``d = 6``. Per trial and
    subsystem, its buffer holds ``[C, B, B]`` Gram matrices; each update
    restricts them to each of the ``F`` maps, ``[F, C, B, B]``; and IWCV's
    held-out fits of the ``F x G`` candidates over ``K`` folds hold each
    fold's sums, the training sums, the damped matrix and its Cholesky
    factor, ``4 [F, G, K, B, B]``. (For a user task with ``d = 6``, 2 trials
    and ``C = 10``, that is 1.4 GB where XLA assigns 1.9 GB; the loop's
    estimate counts ``B`` as ``d + 1``.)
    """
    _, blocks = basis(config, task)
    width, maps = blocks[-1][1], len(blocks)
    matrices = capacity * (1 + maps) + 4 * maps * len(config.nu_grid) * config.folds
    return {
        "feature_maps": trials * task.num_subsystems * matrices * width * width * FLOAT
    }


FAMILY = Family(
    name="basis",
    scenarios=(
        Scenario(
            "R3-basis",
            None,
            style=dict(
                color="tab:cyan",
                marker="<",
                label=r"basis and $\nu$ by IWCV (R$^3$-basis)",
            ),
        ),
    ),
    improver=lambda config, static: r3_basis.r3_basis_improver(
        static, basis(config, static.task)[1]
    ),
    hyperparams=hyperparams,
    keys=KEYS,
    static=lambda config, task, episodes: learner_config(
        config, task, episodes, features=basis(config, task)[0]
    ),
    reports=(
        Reported(
            "nu",
            "the flattening nu of the update",
            summary="nu_chosen_by_scenario",
            selecting_only=True,
        ),
        Reported(
            "basis",
            "the feature map of the updated policy",
            summary="basis_chosen",
            categories="feature_maps",
        ),
        Reported("ess", "effective sample size of the flattened weights w^nu"),
        Reported("em_ess", "effective sample size of the regression weights R' w^nu"),
    ),
    validate=validate,
    check=check,
    memory=memory,
    # Named by the config, whether R3-basis runs or not: its code identity is
    # the config's.
    code=lambda config, directory: tuple(
        features.make(name, directory) for name in config.feature_maps
    ),
)
