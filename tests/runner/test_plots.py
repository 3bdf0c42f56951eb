"""Every figure says what its bands are: panels in their legends, heat maps
in their titles; for both kinds, with and without a sweep. The drawing
process draws the same PNGs, and a failed one leaves the drawing here."""

import sys

import numpy as np
import pytest

from r3jax.runner import drawing, plots, summary
from r3jax.runner.config import load
from r3jax.runner.experiments import make_points, make_task

ONE_STEP = "kind: one_step\nepisodes: [5]\nnu_grid: [0.0, 1.0]\n"
ITERATED = "kind: iterated\nepisodes: [5]\niterations: 2\nscenarios: [NIW, R3]\n"
SWEEP = "sweep: {gamma: [0.9, 0.95], sigma_floor: [0.001, 0.01]}\n"


def _cells(config, points):
    """Arrays of the right shapes, as a cell of this config would hold."""
    rng = np.random.default_rng(0)
    lead = (len(points),) if config.sweep else ()
    trials, grid = config.trials, len(config.nu_grid)
    if config.kind == "one_step":
        shapes = {
            "true_return": (trials, grid),
            "iwcv_stable": (trials, grid),
            "iwcv_ordinary": (trials, grid),
            "iwcv_pooled": (trials, grid),
            "nu_iwcv": (trials,),
        }
    else:
        runs = (len(config.scenarios), trials, config.iterations)
        shapes = {
            "expected_return": runs + (1,),
            "nu": runs + (1,),
            "rho": runs + (1,),
            "sigma": runs + (1,),
            "eval_steps": runs,
            "eval_completed": runs,
        }
    arrays = {k: -rng.uniform(0.5, 1.0, lead + v) for k, v in shapes.items()}
    if "nu_iwcv" in arrays:
        arrays["nu_iwcv"] = np.zeros(lead + (trials,))
    return {"M5": arrays}


def _figures(tmp_path, text):
    """The config of ``text`` (7 trials) and the figures of a run of it."""
    path = tmp_path / "plots.yaml"
    path.write_text(text + "trials: 7\n")
    config = load(path)
    task, _ = make_task(config)
    points = make_points(config, task)
    result = summary.summarise(config, task, _cells(config, points), points)
    result["trials"] = config.trials
    return config, plots.figures(config, result)


@pytest.mark.parametrize(
    "text", [ONE_STEP, ITERATED, ONE_STEP + SWEEP, ITERATED + SWEEP]
)
def test_every_figure_says_its_bands_are_one_standard_error(tmp_path, text):
    config, named = _figures(tmp_path, text)
    legends, titles = [], []
    for _, figure in named:
        for ax in drawing.draw(figure).axes:
            if ax.get_legend() is not None:
                legends.append(ax.get_legend().get_title().get_text())
            elif ax.get_images():
                titles.append(ax.get_title())
    paths = plots.write(named[:1], tmp_path)
    assert [path.name for path in paths] == [named[0][0]] and legends
    assert paths[0].read_bytes().startswith(b"\x89PNG")
    assert all(text.startswith("bands: ± 1 s.e. over 7 trials") for text in legends)
    if config.sweep:
        best = [text for text in legends if text.endswith("each at its best point")]
        # A panel per point, and for iterated runs one of each scenario's best.
        assert len(best) == (config.kind == "iterated")
        assert (len(legends) - len(best)) % 4 == 0
        assert titles and all(
            "± 1 s.e. over 7 trials" in t for t in titles if "nu" not in t
        )


def test_the_drawing_process_draws_what_this_process_draws(tmp_path):
    _, named = _figures(tmp_path, ITERATED + SWEEP)  # panels and heat maps
    process = plots.DrawingProcess()
    process.submit(named)
    assert process.pngs(named) == [drawing.png(figure) for _, figure in named]


@pytest.mark.parametrize(
    "command",
    [(sys.executable, "-c", "import sys; sys.exit(3)"), ("/no/such/python",)],
    ids=["fails", "cannot-start"],
)
def test_a_failed_drawing_process_leaves_the_drawing_here(
    tmp_path, monkeypatch, command
):
    monkeypatch.setattr(plots.DrawingProcess, "COMMAND", command)
    _, named = _figures(tmp_path, ITERATED)
    process = plots.DrawingProcess()
    process.submit(named)
    with pytest.warns(RuntimeWarning, match="the drawing process failed"):
        paths = plots.write(named, tmp_path / "out", process)
    drawn = [drawing.png(figure) for _, figure in named]
    assert [path.read_bytes() for path in paths] == drawn


def test_a_drawing_process_given_no_figures_is_ended(tmp_path):
    _, named = _figures(tmp_path, ITERATED)
    process = plots.DrawingProcess()
    with pytest.warns(RuntimeWarning, match="it was given no figures"):
        assert process.pngs(named) is None
    assert process._process.poll() is not None  # ended, and reaped
    process.close()  # again: harmless


def test_a_drawing_process_draws_only_the_figures_it_was_given(tmp_path):
    _, named = _figures(tmp_path, ITERATED + SWEEP)
    process = plots.DrawingProcess()
    process.submit(named[:1])
    with pytest.warns(RuntimeWarning, match="it was given other figures"):
        paths = plots.write(named, tmp_path / "out", process)
    assert [path.read_bytes() for path in paths] == [
        drawing.png(figure) for _, figure in named
    ]


def test_figures_that_are_not_json_are_drawn_here(tmp_path):
    _, named = _figures(tmp_path, ITERATED)
    named[0][1]["axes"][0]["curves"][0]["style"]["alpha"] = np.float32(0.5)
    process = plots.DrawingProcess()
    process.submit(named)
    with pytest.warns(RuntimeWarning, match="the figures are not JSON"):
        paths = plots.write(named, tmp_path / "out", process)
    assert paths[0].read_bytes().startswith(b"\x89PNG")
