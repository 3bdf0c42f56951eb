"""PNG figures in the style of the paper's: trial means with standard-error bands."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from r3jax.runner.store import atomic_write  # noqa: E402

STYLE = {
    "NIW": dict(color="tab:blue", marker="o", label=r"$\nu=0$ (NIW)"),
    "IW": dict(color="tab:red", marker="s", label=r"$\nu=1$ (IW)"),
    "R3": dict(color="tab:green", marker="^", label=r"$\nu$ by IWCV (R$^3$)"),
    "AIW+IWCV": dict(color="tab:green", marker="^", label=r"AIW+IWCV"),
}


def _band(ax, x, mean, se, **style):
    mean, se = np.asarray(mean), np.asarray(se)
    ax.plot(x, mean, markersize=4, **style)
    ax.fill_between(
        x, mean - se, mean + se, color=style.get("color"), alpha=0.2, linewidth=0
    )


def _legend(ax, trials: int) -> None:
    # Say what the bands are: readers cannot tell s.e. from s.d. or a CI.
    ax.legend(
        fontsize=8, title=f"bands: ± 1 s.e. over {trials} trials", title_fontsize=8
    )


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)
    return path


def _new(title, xlabel, ylabel):
    fig, ax = plt.subplots(figsize=(5.0, 3.6))
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    return fig, ax


def plot(summary: dict, out_dir: Path, trials: int) -> list[Path]:
    """Write one PNG per panel of the summary's figure; returns their paths."""
    out_dir = Path(out_dir)
    experiment = summary["experiment"]
    paths = []
    if experiment == "fig4":
        panels = [
            (
                "true_return",
                "fig4a_true_return.png",
                r"Fig. 4(a): true expected return $J(\hat\theta_{L+1}(\nu))$",
            ),
            (
                "iwcv",
                "fig4b_iwcv.png",
                f"Fig. 4(b): IWCV estimate ({summary['normalizer']} normaliser)",
            ),
        ]
        for key, name, title in panels:
            fig, ax = _new(
                f"{title}, {trials} trials",
                r"flattening parameter $\nu$",
                "expected return",
            )
            for i, m in enumerate(summary["M"]):
                _band(
                    ax,
                    summary["nu"],
                    summary[key][str(m)],
                    summary[f"{key}_se"][str(m)],
                    color=f"C{i}",
                    marker="o",
                    label=f"M = {m}",
                )
            _legend(ax, trials)
            paths.append(_save(fig, out_dir / name))
    elif experiment == "fig5":
        fig, ax = _new(
            f"Fig. 5: one-step expected return, {trials} trials",
            "number of episodes M",
            "expected return",
        )
        for name, curve in summary["return"].items():
            _band(ax, summary["M"], curve, summary["return_se"][name], **STYLE[name])
        _legend(ax, trials)
        paths.append(_save(fig, out_dir / "fig5.png"))
    else:
        blocks = (
            {"": (summary["return"], summary["return_se"])}
            if experiment == "fig9"
            else {
                m: (summary["return"][m], summary["return_se"][m])
                for m in summary["return"]
            }
        )
        for m, (curves, ses) in blocks.items():
            where = "simulated Barrett WAM" if experiment == "fig9" else f"M = {m}"
            fig, ax = _new(
                f"Fig. {experiment[3:]}: {where}, {trials} trials",
                "iteration",
                "expected return",
            )
            for scenario, curve in curves.items():
                style = STYLE.get(scenario, dict(marker=".", label=scenario))
                _band(ax, np.arange(1, len(curve) + 1), curve, ses[scenario], **style)
            _legend(ax, trials)
            name = (
                f"{experiment}.png"
                if experiment == "fig9"
                else f"{experiment}_M{m}.png"
            )
            paths.append(_save(fig, out_dir / name))
    return paths
