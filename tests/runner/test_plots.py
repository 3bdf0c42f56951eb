"""Every figure says what its bands are: panels in their legends, heat maps
in their titles; for both kinds, with and without a sweep. A sweep's panels
are laid out by its axes, and a swept key reads the same in the plots as in
curves.csv. The drawing process draws the same PNGs, and a failed one leaves
the drawing here."""

import csv
import io
import struct
import sys

import numpy as np
import pytest

from r3jax.runner import drawing, plots, summary, sweep
from r3jax.runner.cells import make_points, make_task
from r3jax.runner.config import load
from r3jax.runner.kind import lookup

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


def _run(tmp_path, text):
    """The config of ``text`` (7 trials), its points, cells and summary."""
    path = tmp_path / "plots.yaml"
    path.write_text(text + "trials: 7\n")
    config = load(path)
    task, _ = make_task(config)
    points = make_points(lookup(config.kind), config, task)
    cells = _cells(config, points)
    result = summary.summarise(lookup(config.kind), config, task, cells, points)
    result["trials"] = config.trials
    return config, points, cells, result


def _figures(tmp_path, text):
    """The config of ``text`` (7 trials) and the figures of a run of it."""
    config, _, _, result = _run(tmp_path, text)
    return config, plots.figures(lookup(config.kind), config, result)


def _png_size(data: bytes) -> tuple[int, int]:
    """A PNG's width and height, from its IHDR chunk."""
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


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


def test_a_two_axis_grid_lays_its_panels_out_as_a_grid_of_its_axes(tmp_path):
    _, named = _figures(tmp_path, ITERATED + SWEEP)
    figure = dict(named)["plots_M5.png"]
    assert (figure["rows"], figure["cols"]) == (2, 2)
    assert figure["row_labels"] == ["gamma=0.9", "gamma=0.95"]
    assert figure["col_labels"] == ["sigma_floor=0.001", "sigma_floor=0.01"]
    drawn = drawing.draw(figure)
    grid = [ax for ax in drawn.axes if ax.get_visible()]
    assert len(grid) == 4
    top = [ax.get_title() for ax in grid[:2]]
    assert top == figure["col_labels"]
    left = [text.get_text() for ax in grid[::2] for text in ax.texts]
    assert left == figure["row_labels"]
    width, height = _png_size(drawing.png(figure))
    # Two rows of two panels, not the strip of four that a row of them was.
    assert 0.8 < width / height < 1.6, (width, height)


@pytest.mark.parametrize(
    ("text", "rows", "cols", "margins"),
    [
        # One axis: the points in a row, wrapped at four.
        ("sweep: {gamma: [0.8, 0.85, 0.9, 0.95, 0.99]}\n", 2, 4, False),
        # zip: one sequence of points, however many keys move.
        (SWEEP + "sweep_mode: zip\n", 1, 2, False),
        # Three axes: rows the first, columns the product of the others.
        (
            "sweep: {gamma: [0.9, 0.95], sigma_floor: [0.001, 0.01], "
            "perturbation: [0.1, 0.2, 0.3]}\n",
            2,
            6,
            True,
        ),
    ],
    ids=["one-axis", "zip", "three-axes"],
)
def test_a_sweep_lays_its_panels_out_by_its_axes(tmp_path, text, rows, cols, margins):
    config, points, _, result = _run(tmp_path, ONE_STEP + text)
    layout = plots.sweep_layout(config, result)
    assert (layout.rows, layout.cols) == (rows, cols)
    figure = dict(plots.figures(lookup(config.kind), config, result))[
        "plots_true_return.png"
    ]
    assert (figure["rows"], figure["cols"]) == (rows, cols)
    titles = [ax["title"] for ax in figure["axes"]]
    if margins:
        assert figure["row_labels"] == ["gamma=0.9", "gamma=0.95"]
        # The last axis varies fastest, as the points do.
        assert figure["col_labels"][:2] == [
            "sigma_floor=0.001, perturbation=0.1",
            "sigma_floor=0.001, perturbation=0.2",
        ]
        for i, point in enumerate(result["points"]):
            row, col = divmod(i, cols)
            label = f"{figure['row_labels'][row]}, {figure['col_labels'][col]}"
            assert label == sweep.point_label(point)
        assert titles == [""] * len(points)
    else:
        assert figure["row_labels"] is figure["col_labels"] is None
        assert titles == [sweep.point_label(p.values) for p in points]


def test_a_swept_key_reads_the_same_in_the_plots_as_in_the_csv(tmp_path):
    text = "sweep: {task_params.friction: [0.4, 0.5], optimizer.learning_rate: "
    config, _, _, result = _run(tmp_path, ITERATED + text + "[0.01, 0.1]}\n")
    keys = ["task_params.friction", "optimizer.learning_rate"]
    named = dict(plots.figures(lookup(config.kind), config, result))
    figure = named["plots_M5.png"]
    assert figure["row_labels"] == [
        "task_params.friction=0.4",
        "task_params.friction=0.5",
    ]
    assert figure["col_labels"][0] == "optimizer.learning_rate=0.01"
    heat = drawing.draw(named["plots_heat_final_r3_minus_niw_M5.png"]).axes[0]
    assert [heat.get_ylabel(), heat.get_xlabel()] == keys
    best = named["plots_best_M5.png"]["axes"][0]["curves"]
    assert any("[task_params.friction=0.4" in c["style"]["label"] for c in best)
    assert "task_params.friction=0.4" in summary.table(lookup(config.kind), result)


def test_the_csv_and_the_plots_name_a_key_by_one_function(tmp_path, monkeypatch):
    monkeypatch.setattr(sweep, "display_key", str.upper)
    text = ONE_STEP + "sweep: {task_params.friction: [0.4, 0.5]}\n"
    config, points, cells, result = _run(tmp_path, text)
    header = next(
        csv.reader(
            io.StringIO(summary.curves_csv(lookup(config.kind), config, cells, points))
        )
    )
    assert header[:3] == ["point", "TASK_PARAMS.FRICTION", "M"]
    figure = dict(plots.figures(lookup(config.kind), config, result))[
        "plots_true_return.png"
    ]
    assert figure["axes"][0]["title"] == "TASK_PARAMS.FRICTION=0.4"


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
