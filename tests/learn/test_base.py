"""What the learners share: one static config class, and hyper-parameters
whose first fields are the shared ones, declared once."""

from typing import NamedTuple

import numpy as np
import pytest

import r3jax
from r3jax.learn import base, pg, r3
from r3jax.tasks.plate import Plate

TASK = Plate()


def test_r3_config_is_the_learner_config():
    assert r3jax.R3Config is r3.R3Config is base.LearnerConfig
    assert r3.R3Config(task=TASK) == base.LearnerConfig(task=TASK)


@pytest.mark.parametrize("cls", [r3.Hyperparams, pg.PGHyperparams])
def test_every_learner_s_fields_begin_with_the_shared_ones(cls):
    shared = base.LearnerHyperparams._fields
    assert cls._fields[: len(shared)] == shared
    # The name a stored program gives the class finds it again.
    module = __import__(cls.__module__, fromlist=[cls.__qualname__])
    assert getattr(module, cls.__qualname__) is cls


def test_each_builder_gives_the_shared_fields_as_learner_hyperparams_does():
    values = dict(nu=0.3, nu_grid=(0.0, 0.5, 1.0), gamma=0.9, reuse=False)
    shared = base.learner_hyperparams(TASK, **values)
    for hp in (r3.hyperparams(TASK, **values), pg.pg_hyperparams(TASK, **values)):
        for name, want in shared._asdict().items():
            if name != "task_params":
                np.testing.assert_array_equal(getattr(hp, name), want, err_msg=name)
                assert np.asarray(getattr(hp, name)).dtype == np.asarray(want).dtype


def test_with_learner_fields_refuses_what_it_would_lose_or_repeat():
    with pytest.raises(TypeError, match=r"repeats LearnerHyperparams' \['gamma'\]"):

        @base.with_learner_fields
        class Repeats(NamedTuple):
            gamma: float

    with pytest.raises(TypeError, match="without defaults"):

        @base.with_learner_fields
        class Defaults(NamedTuple):
            rate: float = 0.1

    with pytest.raises(TypeError, match=r"methods \['twice'\]"):

        @base.with_learner_fields
        class Methods(NamedTuple):
            rate: float

            def twice(self):
                return 2 * self.rate


def test_pg_hyperparams_refuse_r3_s_own_fields():
    with pytest.raises(TypeError, match="best_n"):
        pg.pg_hyperparams(TASK, best_n=3)
