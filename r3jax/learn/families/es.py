"""The evolution strategies' families (:mod:`r3jax.learn.es`): evosax's
CMA-ES, SNES and OpenES over the gains, each iteration's ``M`` episodes the
population, none reusing an earlier iteration's episodes.

Each strategy has a learner state of its own (CMA-ES's covariance, SNES's
scales, OpenES's optimiser), so each is a family of one scenario:
:data:`CMA_ES`, :data:`SNES` and :data:`OPEN_ES`. They share the search
scale's key, ``es_sigma_init``, so a sweep over it varies the three alike
and nothing else; the loop's ``init_sigma`` (R^3's action noise, PGPE's
``tau``) is not theirs. They import their learner, and evosax with it, only
when they build a program.
"""

from r3jax.core.domains import POSITIVE
from r3jax.learn.family import Family, Key, Reported, Scenario, loop_hyperparams

SIGMA_INIT = Key(
    "es_sigma_init",
    float,
    0.2,
    "the evolution strategies' initial search scale s over the gains (CMA-ES's "
    "step size, SNES's scale of every gain, OpenES's fixed scale).",
    domain=POSITIVE,
    traced=True,
)
LEARNING_RATE = Key(
    "open_es_learning_rate",
    float,
    0.1,
    "OpenES's SGD rate on the search distribution's mean.",
    domain=POSITIVE,
    traced=True,
)

REPORTS = (
    Reported(
        "search_std",
        "the search distribution's standard deviation of every gain",
        csv=False,
    ),
    Reported("best_return", "the largest episode return the strategy was told"),
)


def _shared(config, task_params, scenario) -> dict:
    """The loop's fields, the search scale standing for ``init_sigma``."""
    shared = loop_hyperparams(config, task_params, scenario)
    return {**shared, "init_sigma": config.es_sigma_init, "reuse": False}


def _hyperparams(config, task, task_params, scenario):
    from r3jax.learn import es

    return es.es_hyperparams(task, **_shared(config, task_params, scenario))


def _open_es_hyperparams(config, task, task_params, scenario):
    from r3jax.learn import es

    return es.open_es_hyperparams(
        task,
        learning_rate=config.open_es_learning_rate,
        **_shared(config, task_params, scenario),
    )


def _improver_of(name: str):
    def improver(config, static):
        from r3jax.learn import es

        return es.es_improver(static, es.STRATEGIES[name])

    return improver


def _even_population(config, fail, directory) -> None:
    # Every family's validate sees every config: only OpenES's runs need it.
    odd = [m for m in config.episodes if m % 2]
    if odd and OPEN_ES.scenarios[0].name in config.scenarios:
        fail("episodes", f"OpenES needs an even population M, got {odd[0]}")


def _family(name: str, scenario: Scenario, **fields) -> Family:
    """A family of the one ``scenario`` (``fields`` replace the defaults)."""
    defaults = dict(hyperparams=_hyperparams, keys=(SIGMA_INIT,), reports=REPORTS)
    return Family(
        name=name,
        scenarios=(scenario,),
        improver=_improver_of(scenario.name),
        **{**defaults, **fields},
    )


CMA_ES = _family(
    "cma_es",
    Scenario("CMA-ES", style=dict(color="tab:green", marker="h", label="CMA-ES")),
)
SNES = _family(
    "snes", Scenario("SNES", style=dict(color="tab:olive", marker="p", label="SNES"))
)
OPEN_ES = _family(
    "open_es",
    Scenario("OpenES", style=dict(color="tab:cyan", marker="X", label="OpenES")),
    hyperparams=_open_es_hyperparams,
    keys=(SIGMA_INIT, LEARNING_RATE),
    validate=_even_population,
)
