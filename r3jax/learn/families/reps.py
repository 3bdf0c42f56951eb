"""Episodic REPS's family (:mod:`r3jax.learn.reps`): reward-weighted
regression whose temperature is set at every update by the KL bound
``reps_epsilon`` (docs/design.md, D25).

REPS learns on the newest dataset alone, IW-REPS reuses the whole buffer
with sample weights ``w^nu``, ``nu = 1``, and AIW-REPS with ``nu`` by IWCV,
as R^3 chooses it. The names follow the reuse learners' (IW-PGPE,
AIW-PGPE): the prefix says how old episodes are weighted.
"""

from r3jax.core.domains import POSITIVE
from r3jax.learn import reps
from r3jax.learn.family import (
    FLOAT,
    Family,
    Key,
    Reported,
    Scenario,
    loop_hyperparams,
)

EPSILON = Key(
    "reps_epsilon",
    float,
    0.5,
    "REPS's bound epsilon on KL(p || q), the relative entropy of each "
    "update's episode weights p from the sample weights q (uniform on the "
    "newest dataset, or w^nu over the buffer); positive; traced: a sweep over "
    "it is one program.",
    domain=POSITIVE,
    traced=True,
)

SCENARIOS = (
    # On D^L alone every weight is 1: it reports nu = 0.
    Scenario(
        "REPS",
        0.0,
        {"reuse": False},
        dict(color="tab:cyan", marker="h", linestyle="--", label="REPS (no reuse)"),
    ),
    Scenario(
        "IW-REPS",
        1.0,
        style=dict(color="tab:cyan", marker="H", label=r"IW-REPS ($\nu=1$)"),
    ),
    Scenario(
        "AIW-REPS",
        None,
        style=dict(color="teal", marker="p", label=r"AIW-REPS ($\nu$ by IWCV)"),
    ),
)


def hyperparams(config, task, task_params, scenario: Scenario):
    """One scenario's :class:`r3jax.learn.reps.REPSHyperparams`."""
    return reps.reps_hyperparams(
        task,
        **loop_hyperparams(config, task_params, scenario),
        **{"reuse": True, **scenario.resolved(config)},
        epsilon=config.reps_epsilon,
    )


def memory(config, task, trials: int, runs: int, capacity: int) -> dict[str, float]:
    """AIW-REPS's IWCV holds, beside the loop's R^3 IWCV, the ``[G, C]``
    sample weights, temperatures' exponents and REPS weights of every
    candidate, per trial and subsystem (the scenarios that choose run one at
    a time)."""
    own = sum(name == "AIW-REPS" for name in config.scenarios)
    size = own * trials * len(config.nu_grid) * capacity * task.num_subsystems
    return {"iterations": size * FLOAT * 3}


FAMILY = Family(
    name="reps",
    scenarios=SCENARIOS,
    improver=lambda config, static: reps.reps_improver(static),
    hyperparams=hyperparams,
    keys=(EPSILON,),
    reports=(
        Reported(
            "nu",
            "the flattening nu of the sample weights w^nu",
            summary="nu_chosen_by_scenario",
            selecting_only=True,
        ),
        Reported(
            "eta",
            "REPS's temperature eta, the minimiser of its dual",
            summary="eta_by_scenario",
        ),
        Reported(
            "kl",
            "KL(p || q) of the update's weights, at most reps_epsilon",
            summary="kl_by_scenario",
        ),
        Reported("ess", "effective sample size of the flattened weights w^nu"),
        Reported("em_ess", "effective sample size of the regression weights p"),
    ),
    memory=memory,
)
