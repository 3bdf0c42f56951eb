"""The experiment kinds r3jax ships (:class:`r3jax.runner.kind.Kind`), one
module or package each, found by :func:`r3jax.runner.kind.lookup`:

* :mod:`.one_step`: one AIW update from one dataset (Figs. 4 and 5);
* :mod:`.iterated`: whole learning runs in several scenarios (Figs. 6 and 9).
"""
