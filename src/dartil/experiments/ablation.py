"""``dartil reproduce ablation``: which of the authors' differences moves which number.

The ablation spec (:func:`dartil.experiments.specs.figure_spec` ``("ablation")``) has one
panel per variant: the paper's text, the text with one of the authors' differences
switched on (:data:`dartil.experiments.specs.AUTHORS_DIFFERENCES`), and all of them
together (the authors' protocol). Every panel has the same five lines. This module turns
its results into one table (variants by lines: the final normalised reward, its standard
error over layouts, and its change from the text) and one plot.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dartil.experiments.plots import final_summary, save_figure
from dartil.experiments.specs import FigureSpec

__all__ = ["ablation_table", "plot_ablation"]


def ablation_table(frame, spec: FigureSpec, metric: str | None = None):
    """One row per (variant, line): the final value of the spec's metric (``value``), its
    s.e. and the change from the paper's text."""
    summary = final_summary(frame, metric or spec.metric)
    baseline = summary[summary["panel"] == spec.panels[0].name].set_index("method")["mean"]
    rows = []
    for panel in spec.panels:
        for line in panel.methods:
            found = summary[(summary["panel"] == panel.name) & (summary["method"] == line.label)]
            if found.empty:
                continue
            mean = float(found["mean"].iloc[0])
            rows.append(
                {
                    "variant": panel.name,
                    "line": line.label,
                    "value": mean,
                    "sem": float(found["sem"].iloc[0]),
                    "change": mean - float(baseline.get(line.label, np.nan)),
                    "epsilon": float(found["epsilon"].iloc[0]),
                    "surrogate_loss_rate": float(found["surrogate_loss_rate"].iloc[0]),
                }
            )
    import pandas as pd

    return pd.DataFrame(rows)


def plot_ablation(frame, spec: FigureSpec, path: str | Path) -> list[Path]:
    """A dot per variant and line (the final value, one s.e. bars), a column per line and
    a row per metric (Fig. 4's ablation: the steps, then their running mean); the paper's
    text is the dashed reference. PNG and SVG."""
    import textwrap

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = [panel.name for panel in spec.panels]
    tables = [ablation_table(frame, spec, metric) for metric in spec.metrics]
    lines = list(dict.fromkeys(tables[0]["line"]))
    width, height = 3.5 * len(lines) + 2.0, 0.45 * len(variants) + 1.4
    figure, axes = plt.subplots(
        len(tables), len(lines), figsize=(width, height * len(tables) + 0.6), squeeze=False
    )
    positions = np.arange(len(variants))[::-1]
    for row, (metric, table) in enumerate(zip(spec.metrics, tables, strict=True)):
        for axis, line in zip(axes[row], lines, strict=True):
            rows = table[table["line"] == line].set_index("variant").reindex(variants)
            axis.errorbar(rows["value"], positions, xerr=rows["sem"], fmt="o", ms=4)
            axis.axvline(rows["value"].iloc[0], color="black", lw=0.8, ls="--")
            if row == 0:
                axis.set_title(line, fontsize=9)
            axis.set_xlabel(spec.label_of(metric), fontsize=8)
            axis.set_yticks(positions, variants if axis is axes[row][0] else [], fontsize=8)
            axis.grid(alpha=0.3)
    # (wrapped to the figure's width: about 9 characters an inch at the title's size)
    figure.suptitle(textwrap.fill(spec.heading, width=int(9 * width)), fontsize=10)
    figure.tight_layout()
    return save_figure(figure, path)
