"""PGPE's family (:mod:`r3jax.learn.pgpe`): exploration in parameter space,
the gains drawn per episode, ``theta ~ N(eta, diag tau^2)``. PGPE learns on
the newest dataset alone, IW-PGPE reuses the buffer with ``nu = 1`` and
AIW-PGPE with ``nu`` by IWCV; the optimiser is the config's ``optimizer``
(:mod:`.pg`)."""

from r3jax.learn.families.pg import (
    GRADIENT_REPORTS,
    OPTIMIZER,
    fold_memory,
    gradient_hyperparams,
    optimizer,
    validate_optimizer,
)
from r3jax.learn.family import Family, Reported, Scenario


def _improver(config, static):
    from r3jax.learn import pgpe

    return pgpe.pgpe_improver(static, optimizer(config))


SCENARIOS = (
    Scenario(
        "PGPE",
        0.0,
        {"reuse": False},
        dict(color="black", marker="1", linestyle="--", label="PGPE (no reuse)"),
    ),
    Scenario(
        "IW-PGPE",
        1.0,
        style=dict(color="dimgray", marker="2", label=r"IW-PGPE ($\nu=1$)"),
    ),
    Scenario(
        "AIW-PGPE",
        None,
        style=dict(color="black", marker="*", label=r"AIW-PGPE ($\nu$ by IWCV)"),
    ),
)

FAMILY = Family(
    name="pgpe",
    scenarios=SCENARIOS,
    improver=_improver,
    hyperparams=gradient_hyperparams,
    keys=(OPTIMIZER,),
    reports=(
        *GRADIENT_REPORTS,
        Reported("tau", "the hyper-policy's exploration tau of every gain", csv=False),
    ),
    validate=validate_optimizer,
    memory=fold_memory(tuple(s.name for s in SCENARIOS)),
)
