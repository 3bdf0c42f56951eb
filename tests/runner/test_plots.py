"""Every figure says what its bands are."""

import pytest

from r3jax.runner import plots

CURVE, SE = [-1.0, -0.9], [0.01, 0.02]
SUMMARIES = {
    "fig4": {
        "experiment": "fig4",
        "normalizer": "pooled",
        "nu": [0.0, 1.0],
        "M": [5],
        "true_return": {"5": CURVE},
        "true_return_se": {"5": SE},
        "iwcv": {"5": CURVE},
        "iwcv_se": {"5": SE},
    },
    "fig5": {
        "experiment": "fig5",
        "M": [5, 10],
        "return": {"NIW": CURVE, "IW": CURVE, "AIW+IWCV": CURVE},
        "return_se": {"NIW": SE, "IW": SE, "AIW+IWCV": SE},
    },
    "fig6": {
        "experiment": "fig6",
        "return": {"5": {"NIW": CURVE, "R3": CURVE}},
        "return_se": {"5": {"NIW": SE, "R3": SE}},
    },
    "fig9": {
        "experiment": "fig9",
        "return": {"NIW": CURVE, "R3": CURVE},
        "return_se": {"NIW": SE, "R3": SE},
    },
}


@pytest.mark.parametrize("experiment", sorted(SUMMARIES))
def test_every_legend_says_the_bands_are_one_standard_error(
    tmp_path, monkeypatch, experiment
):
    legends = []

    def keep_legend(fig, path):
        legends.extend(ax.get_legend().get_title().get_text() for ax in fig.axes)
        plots.plt.close(fig)
        return path

    monkeypatch.setattr(plots, "_save", keep_legend)
    paths = plots.plot(SUMMARIES[experiment], tmp_path, trials=7)
    assert paths and len(legends) == len(paths)
    assert all(text == "bands: ± 1 s.e. over 7 trials" for text in legends)
