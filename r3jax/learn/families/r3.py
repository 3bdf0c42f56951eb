"""R^3's family: one improver (:func:`r3jax.learn.r3.r3_improver`), its
scenarios told apart by traced numbers alone.

NIW (``nu = 0``), IW (``nu = 1``), R3 (``nu`` by IWCV), RWR (the newest
dataset only: no reuse), AIW (the config's ``nu``), RWR-best (the ``best_n``
buffered episodes of largest return: PoWER's reuse heuristic), R3-age (a
flattening per dataset, ``nu_l = nu0 rho^(L-1-l)``, ``(nu0, rho)`` by IWCV;
``docs/design.md``, D19) and ``nu=<value>`` for any other fixed flattening.
"""

from r3jax.core.domains import Interval
from r3jax.learn import r3
from r3jax.learn.family import (
    Comparison,
    Family,
    From,
    Key,
    Reported,
    Scenario,
    iwcv_bytes,
    learner_config,
    loop_hyperparams,
)

UNIT = Interval(0.0, 1.0)

KEYS = (
    Key(
        "nu",
        float,
        0.5,
        "the flattening parameter of the AIW scenario.",
        domain=UNIT,
        traced=True,
    ),
    Key(
        "best_n",
        int,
        5,
        "the n of RWR-best, in [1, iterations * M] (the buffer's capacity, for "
        "the smallest M) when that scenario runs.",
        traced=True,
    ),
    Key(
        "age_decay_grid",
        tuple[float, ...],
        (0.5, 0.75, 1.0),
        "IWCV candidates for R3-age's decay rho, each in (0, 1]; 1 gives every "
        "dataset the same nu, as R3. While R3-age runs, every scenario of R^3's "
        "family scores the whole grid (len times the work of R3's).",
        domain=Interval(0.0, 1.0, low_open=True),
    ),
)

SCENARIOS = (
    Scenario(
        "NIW", 0.0, style=dict(color="tab:blue", marker="o", label=r"$\nu=0$ (NIW)")
    ),
    Scenario("IW", 1.0, style=dict(color="tab:red", marker="s", label=r"$\nu=1$ (IW)")),
    Scenario(
        "R3",
        None,
        style=dict(color="tab:green", marker="^", label=r"$\nu$ by IWCV (R$^3$)"),
    ),
    # On D^L alone every nu gives the same step; it reports 0.
    Scenario(
        "RWR",
        0.0,
        {"reuse": False},
        dict(color="tab:gray", marker="x", label="RWR (no reuse)"),
    ),
    Scenario(
        "AIW",
        From("nu"),
        style=dict(color="tab:purple", marker="d", label=r"AIW (fixed $\nu$)"),
    ),
    # It ignores the importance weights: 0.
    Scenario(
        "RWR-best",
        0.0,
        {"best_n": From("best_n")},
        dict(color="tab:brown", marker="v", label="RWR-best (n best episodes)"),
    ),
    Scenario(
        "R3-age",
        None,
        {"age_decay_grid": From("age_decay_grid")},
        dict(
            color="tab:olive",
            marker=">",
            label=r"$\nu_l=\nu_0\rho^{L-1-l}$ by IWCV (R$^3$-age)",
        ),
    ),
)


def fixed_flattening(name: str) -> Scenario | None:
    """``nu=<value>``: a fixed flattening (checked in [0, 1] by
    :func:`validate`); any other name is not this family's."""
    if not name.startswith("nu="):
        return None
    try:
        nu = float(name[3:])
    except ValueError:
        return None
    return Scenario(name, nu)


def age_decay_grid_size(config) -> int:
    """``R``: R3-age's decays, or 1 (R^3's ``rho = 1``) when it does not run."""
    return len(config.age_decay_grid) if "R3-age" in config.scenarios else 1


def hyperparams(config, task, task_params, scenario: Scenario) -> r3.Hyperparams:
    """R3-age's ``age_decay_grid`` is the config's; the others' all 1 (of the
    same length), so that R3 stays R3."""
    settings = {
        "age_decay_grid": (1.0,) * age_decay_grid_size(config),
        "reuse": True,
        "best_n": 0,
        **scenario.resolved(config),
    }
    return r3.hyperparams(
        task, **loop_hyperparams(config, task_params, scenario), **settings
    )


def static(config, task, episodes: int) -> r3.R3Config:
    return learner_config(
        config, task, episodes, age_decay_grid_size=age_decay_grid_size(config)
    )


def validate(config, fail, directory) -> None:
    for name in config.scenarios:
        scenario = fixed_flattening(name)
        if scenario is not None and not 0.0 <= scenario.nu <= 1.0:
            fail("scenarios", f"{name}: nu must lie in [0, 1]")
    capacity = config.iterations * min(config.episodes)
    if config.best_n < 1 or (
        "RWR-best" in config.scenarios and config.best_n > capacity
    ):
        fail(
            "best_n",
            f"must lie in [1, iterations * M = {capacity}] (the buffer's "
            f"capacity), got {config.best_n}",
        )
    if not config.age_decay_grid:
        fail("age_decay_grid", "every rho must lie in (0, 1], got []")


def memory(config, task, trials: int, runs: int, capacity: int) -> dict[str, float]:
    """R3-age's grid: every R^3 scenario's IWCV scores ``R`` decays, ``R - 1``
    times the work of R^3's that the loop's estimate counts."""
    extra = age_decay_grid_size(config) - 1
    parts = iwcv_bytes(config, task, trials, runs, capacity)
    return {key: extra * size for key, size in parts.items()}


FAMILY = Family(
    name="r3",
    scenarios=SCENARIOS,
    improver=lambda config, static: r3.r3_improver(static),
    hyperparams=hyperparams,
    keys=KEYS,
    static=static,
    reports=(
        Reported(
            "nu",
            "the flattening nu of the update (R3-age: nu0)",
            summary="nu_chosen_by_scenario",
            selecting_only=True,
            headline=("nu_chosen", "R3"),
        ),
        Reported(
            "rho",
            "R3-age's decay rho across datasets (1 for the others)",
            summary="rho_chosen_by_scenario",
            selecting_only=True,
        ),
        Reported("ess", "effective sample size of the flattened weights w^nu"),
        Reported("em_ess", "effective sample size of the regression weights R' w^nu"),
    ),
    comparisons=(
        Comparison(
            "final_minus_niw", "R3", "NIW", "final J(R3) - J(NIW)", "final_r3_minus_niw"
        ),
    ),
    resolve=fixed_flattening,
    validate=validate,
    memory=memory,
)
