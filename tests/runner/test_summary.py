"""``curves.csv``'s writer: byte for byte what ``csv.writer`` writes."""

import csv
import io

import numpy as np
import pytest

from r3jax.runner.summary import _csv_lines


def _csv_writer(rows, prefix=()):
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows(prefix + tuple(r) for r in rows)
    return out.getvalue()


ROWS = [
    # The iterated kind's shape: a scenario, integers, float32 values as floats.
    [
        ("NIW", t, i, *np.float32(np.random.default_rng(t).normal(size=3)).tolist())
        for t in range(3)
        for i in range(2)
    ],
    [("R3", 0, float("nan"), float("inf"), -0.0, 1e-300, True)],
    [("a,b", 1.0)],  # needs quotes
    [('say "x"', 1.0)],
    [("two\nlines", 1.0)],
    [(None, 1.0)],  # csv writes None as an empty field
    [("x", 1), ("y", 2.5)],  # a column whose type changes
    [("", 1.0), ("%s %d", 2)],
    [("", 1.0), ("%s %d", 2.0)],  # empty and % strings on the fast path
    [("",)],  # csv quotes a lone empty field
    [("x",)],
    [(1, 2), (3,)],  # rows of different lengths
    [],
]
PREFIXES = [(), (0, 5), (1, "p%q", "a,b", 20), (2, "0.1 0.2", 5), ("",), (None,)]


@pytest.mark.parametrize("rows", ROWS)
@pytest.mark.parametrize("prefix", PREFIXES)
def test_the_csv_lines_are_what_csv_writer_writes(rows, prefix):
    assert _csv_lines(rows, prefix) == _csv_writer(rows, prefix)
