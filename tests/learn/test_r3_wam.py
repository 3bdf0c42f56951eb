"""A tiny R^3 run on the Barrett WAM, end to end through the runner, under jit.

2 trials, M = 2 episodes (K = 2 folds), N = 50 steps, 2 iterations: the
smallest run that exercises both subsystems' fits, IWCV and the MJX rollouts.
One compile of the arm program takes about 17 s on 2 cores.
"""

import json

import numpy as np

from r3jax.runner import cli
from tests.conftest import assert_run_arrays_finite

TINY_FIG9 = """\
experiment: fig9
kind: iterated
task: wam
trials: 2
episodes: [2]
folds: 2
steps: 50
iterations: 2
gamma: 0.99
nu_grid: [0.0, 0.5, 1.0]
eval_episodes: 2
"""


def test_tiny_r3_run_on_the_arm(tmp_path):
    config = tmp_path / "fig9.yaml"
    config.write_text(TINY_FIG9)
    out = tmp_path / "run"
    status = cli.main(
        [
            "run",
            str(config),
            "--out",
            str(out),
            "--quiet",
            "--cache-dir",
            str(tmp_path / "cache"),
        ]
    )
    assert status == 0
    with np.load(out / "arrays.npz") as stored:
        arrays = {key: stored[key] for key in stored.files}
    # [scenarios, trials, iterations, subsystems (roll, pitch), ...]
    assert arrays["M2/expected_return"].shape == (3, 2, 2, 2)
    assert arrays["M2/k"].shape == (3, 2, 2, 2, 3)
    assert arrays["M2/iwcv"].shape == (3, 2, 2, 2, 3)
    assert_run_arrays_finite(arrays, [False, False, True])  # NIW, IW, R3
    # Returns are sums of non-positive rewards; the policy moved.
    assert np.all(arrays["M2/expected_return"] < 0)
    k = arrays["M2/k"]
    assert not np.allclose(k[:, :, 0], k[:, :, 1])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["experiment"] == "fig9" and summary["iterations"] == 2
    assert set(summary["return"]["2"]) == {"NIW", "IW", "R3"}
    assert set(summary["return_roll"]["2"]) == {"NIW", "IW", "R3"}
    total = np.asarray(summary["return"]["2"]["R3"])
    parts = np.asarray(summary["return_roll"]["2"]["R3"]) + np.asarray(
        summary["return_pitch"]["2"]["R3"]
    )
    np.testing.assert_allclose(total, parts, rtol=1e-6)
    assert (out / "fig9_M2.png").read_bytes().startswith(b"\x89PNG")
    # Termination: the evaluation episodes report how long the ball stayed on.
    assert np.all((arrays["M2/eval_steps"] >= 1) & (arrays["M2/eval_steps"] <= 50))
