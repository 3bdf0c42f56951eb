"""The memory estimate that refuses cells too big to fit, before compiling."""

from pathlib import Path

import pytest

from r3jax.runner import memory
from r3jax.runner.config import load
from r3jax.runner.experiments import make_points, make_task

CONFIGS = sorted((Path(__file__).parents[2] / "configs").glob("*.yaml"))


@pytest.mark.parametrize(
    ("text", "size"),
    [("8G", 8 * 2**30), ("512M", 512 * 2**20), ("1.5k", 1536), ("100", 100)],
)
def test_sizes_parse(text, size):
    assert memory.parse_size(text) == size


@pytest.mark.parametrize("text", ["", "lots", "-1G", "0", "1X"])
def test_bad_sizes_are_refused(text):
    with pytest.raises(ValueError):
        memory.parse_size(text)


@pytest.mark.parametrize(
    "path", [p for p in CONFIGS if p.stem != "fig9"], ids=lambda p: p.name
)
def test_shipped_configs_fit_easily(path):
    config = load(path)
    task, _ = make_task(config)
    points = len(make_points(config, task))
    for m in config.episodes:
        assert sum(memory.cell_bytes(config, task, points, m).values()) < 2**30


def test_the_estimate_scales_with_trials_and_points(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("kind: iterated\n")
    config = load(path)
    task, _ = make_task(config)
    one = sum(memory.cell_bytes(config, task, 1, 5).values())
    assert sum(memory.cell_bytes(config, task, 4, 5).values()) == pytest.approx(4 * one)
    bigger = load(path, ("trials=40",))
    assert sum(memory.cell_bytes(bigger, task, 1, 5).values()) == pytest.approx(2 * one)
