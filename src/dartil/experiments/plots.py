"""Plots mirroring the paper's panels, and the numbers printed beside them.

Each panel: the figure's metric (normalised performance for the Grid World, time steps
before a crash for driving) against demonstrations, the mean over environments (trials)
with a band of one standard error, one line per method, labelled as in the paper, and the
supervisor's level as a dashed line.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from dartil.experiments.specs import RUNNING_MEAN, X_AXES, FigureSpec
from dartil.files import atomic_writer
from dartil.methods import METHODS

__all__ = [
    "curves",
    "final_summary",
    "plot_figure",
    "save_figure",
    "supervisor_level",
    "with_running_mean",
]


def with_running_mean(frame, metric: str):
    """``frame`` with the column ``running_mean_<metric>``: in each run (panel, method,
    environment), the mean of ``metric`` over its iterations 0..n, which with equal
    evaluations per iteration is the mean of every evaluation since the run began (the
    value the authors' driving script reports, supervised_agent.py:65-66, 83)."""
    frame = frame.sort_values(["panel", "method", "environment", "iteration"], kind="stable")
    runs = frame.groupby(["panel", "method", "environment"], sort=False)[metric]
    column = runs.transform(lambda values: values.expanding().mean())
    return frame.assign(**{RUNNING_MEAN + metric: column}).sort_index()


def curves(frame, metric: str = "normalized_reward"):
    """Mean and standard error over environments of ``metric`` per (panel, method, iteration)."""
    if metric.startswith(RUNNING_MEAN) and metric not in frame:
        frame = with_running_mean(frame, metric.removeprefix(RUNNING_MEAN))
    grouped = frame.groupby(["panel", "method", "iteration"], sort=False)
    # (the noise trace, and the gated family's counts, where the table has them)
    optional = {
        name: (name, "mean")
        for name in (
            "noise_trace",
            "interventions",
            "robot_steps",
            "samples",
            "supervisor_loss_rate",
        )
        if name in frame
    }
    table = grouped.agg(
        x=("x", "mean"),
        mean=(metric, "mean"),
        std=(metric, "std"),
        n=(metric, "size"),
        surrogate_loss_rate=("surrogate_loss_rate", "mean"),
        epsilon=("epsilon", "mean"),
        **optional,
    ).reset_index()
    table["sem"] = (table["std"] / np.sqrt(table["n"])).fillna(0.0)
    return table


def final_summary(frame, metric: str = "normalized_reward"):
    """The last iteration of each (panel, method): mean, s.e., J/T and eps."""
    table = curves(frame, metric)
    last = table.groupby(["panel", "method"], sort=False)["iteration"].transform("max")
    return table[table["iteration"] == last].drop(columns=["std"]).reset_index(drop=True)


def plot_figure(frame, spec: FigureSpec, path: str | Path) -> list[Path]:
    """Draw the figure, a row per metric; writes ``path`` as PNG and SVG, returns both.

    (An ablation's plot is :func:`dartil.experiments.ablation.plot_ablation`; the plot a
    spec gets is chosen by :func:`dartil.experiments.figures.draw`.)
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # A row per metric against the x-axis, then the main metric against each extra one.
    rows = [(metric, "x", spec.x_label) for metric in spec.metrics] + [
        (spec.metric, axis, X_AXES[axis]) for axis in spec.extra_x_axes
    ]
    trials = _trials_shown(frame)
    cells = sum(trials.values())
    total = spec.environments * sum(len(panel.methods) for panel in spec.panels)
    figure, axes = plt.subplots(
        len(rows),
        len(spec.panels),
        figsize=(5.2 * len(spec.panels), 4.0 * len(rows)),
        squeeze=False,
        sharey="row",
    )
    for row, (metric, x, x_label) in enumerate(rows):
        table = curves(frame, metric)
        for axis, panel in zip(axes[row], spec.panels, strict=True):
            for index, method in enumerate(panel.methods):
                if x != "x" and not METHODS[method.method].gated:
                    continue  # (the ungated lines have no takeovers to count)
                line = table[(table["panel"] == panel.name) & (table["method"] == method.label)]
                if line.empty:
                    continue
                shown = trials.get((panel.name, method.label), 0)
                label = method.label + (
                    f" ({shown} of {spec.environments})" if shown < spec.environments else ""
                )
                # (a line's colour is its place in the panel: the same in every row)
                (drawn,) = axis.plot(
                    line[x], line["mean"], marker="o", ms=3, label=label, color=f"C{index % 10}"
                )
                axis.fill_between(
                    line[x],
                    line["mean"] - line["sem"],
                    line["mean"] + line["sem"],
                    color=drawn.get_color(),
                    alpha=0.2,
                )
            level = supervisor_level(frame, panel.name, metric)
            if np.isfinite(level):
                axis.axhline(level, color="black", lw=0.8, ls="--", label="Supervisor")
            if row == 0:
                axis.set_title(panel.name)
            axis.set_xlabel(x_label)
            axis.grid(alpha=0.3)
            # (a loss falls by decades: log)
            loss = metric.startswith(("surrogate_loss", "supervisor_loss"))
            if loss:
                axis.set_yscale("log", nonpositive="clip")
            axis.legend(fontsize=7, loc="upper right" if loss else "lower right")
        axes[row][0].set_ylabel(spec.label_of(metric))
    title = spec.heading
    if cells < total:
        title += f"; so far {cells} of its {total} cells"
    # (wrapped to the figure's width: about 9 characters an inch at the title's size)
    figure.suptitle(textwrap.fill(title, width=int(9 * figure.get_figwidth())))
    figure.tight_layout()
    return save_figure(figure, path)


def _trials_shown(frame) -> dict[tuple[str, str], int]:
    """(panel, method) -> how many of its runs (environments, trials) ``frame`` holds: all
    of them for a finished figure, fewer for the results so far (``dartil status
    --plot``), which the legend then says."""
    runs = frame.groupby(["panel", "method"], sort=False)["environment"].nunique()
    return {key: int(count) for key, count in runs.items()}


def supervisor_level(frame, panel: str, metric: str = "reward") -> float:
    """The supervisor's level of ``metric`` in ``panel``: 1 normalised, else its mean
    return over the panel's runs (each run samples its own); NaN where unknown (success
    rates)."""
    metric = metric.removeprefix(RUNNING_MEAN)
    if metric == "normalized_reward":
        return 1.0
    rows = frame[frame["panel"] == panel]
    if metric != "reward" or "supervisor_return" not in rows:
        return float("nan")
    return float(rows.groupby(["method", "environment"])["supervisor_return"].first().mean())


#: Suffixes a plot path may end in: it is written as PNG and SVG beside it, whichever.
_IMAGE_SUFFIXES = (".png", ".svg", ".pdf", ".jpg", ".jpeg", ".gif")


def save_figure(figure, path: str | Path) -> list[Path]:
    """Write ``figure`` as PNG and SVG beside ``path``, each atomically; close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    # Only an image's suffix is taken off: a dot inside the name stays ("fig.v2.png").
    stem = path.with_suffix("") if path.suffix.lower() in _IMAGE_SUFFIXES else path
    stem.parent.mkdir(parents=True, exist_ok=True)
    written = []
    for suffix in (".png", ".svg"):
        target = stem.with_name(stem.name + suffix)
        # Never a half-written plot, nor two runs' temporary files crossed (each its own).
        with atomic_writer(target) as file:
            figure.savefig(file, dpi=120, format=suffix[1:])
        written.append(target)
    plt.close(figure)
    return written
