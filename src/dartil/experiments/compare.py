"""Comparisons of the methods (``dartil compare``): on random Grid Worlds, or on any env.

:func:`gridworld_comparison` runs each method on the Grid World of each ``layout_seed``,
with the tabular supervisor of that layout; :func:`comparison` runs each method
on one env and supervisor over several trials (root seeds ``seed + trial``). Both give a
tidy table, one row per (layout or trial, method, iteration); :func:`summarise` gives the
last iteration's mean and standard error, and :func:`plot_comparison` the curves.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from dartil.backends import BackendConfig, BackendReuse
from dartil.experiments.domains import DOMAINS, Setting
from dartil.learners import make_learner
from dartil.methods import DART, BehaviorCloning, DAgger, FixedNoise, Method, Mixture
from dartil.run_config import Budget, DataOptions, Persistence, RunConfig
from dartil.tracking import TrackingConfig, tracked
from dartil.train import train

__all__ = [
    "DEFAULT_METHODS",
    "CompareOptions",
    "comparison",
    "gridworld_comparison",
    "plot_comparison",
    "summarise",
]

#: The paper's methods, as ``dartil compare`` runs them.
DEFAULT_METHODS: tuple[Method, ...] = (
    BehaviorCloning(),
    DAgger(),
    Mixture(0.5),
    FixedNoise(0.5),
    DART(epsilon0=0.5),
)


@dataclass(frozen=True)
class CompareOptions:
    """What every run of a comparison shares (the run's template: a
    :class:`~dartil.run_config.RunConfig` less its env, supervisor and method, which
    each trial gives), and what the comparison does with its runs.

    ``learner`` is a name in :data:`dartil.learners.LEARNERS`, an import string or an
    estimator (a fresh one per run, with ``learner_options``); ``budget`` and ``data``
    are every run's (``Budget(6, 20, 20)`` and no data options by default); ``seed`` is
    the first trial's root seed. ``on_cell`` is called after each run, and ``on_rows``
    with its rows (the table's, as dicts: a caller keeps the finished runs of a
    comparison that stops). With ``tracking``, each run's trackers are named
    ``<tracking_name>/<layout or trial>/<method>``. With ``checkpoint`` (a directory),
    each run keeps its state in ``checkpoint/<layout or trial>/<method>``
    (``train(checkpoint=)``): the same comparison again reads its finished runs back and
    goes on inside the one that stopped; a run of other options is refused there.

    :meth:`of` takes the fields of ``Budget`` and ``DataOptions`` as flat keywords too
    (``iterations=4, raw_actions=True``), as :func:`comparison` does.
    """

    learner: Any = "linear-svc"
    learner_options: tuple[tuple[str, Any], ...] = ()
    budget: Budget = field(default_factory=lambda: Budget(6, 20, 20))
    data: DataOptions = field(default_factory=DataOptions)
    backend: BackendConfig | None = None
    checkpoint: str | None = None
    normalization: str = "auto"
    seed: int = 0
    on_cell: Callable[[], None] | None = None
    on_rows: Callable[[list[dict]], None] | None = None
    tracking: TrackingConfig | None = None
    tracking_name: str = "compare"

    def __post_init__(self) -> None:
        if self.data.initial_data is not None or self.data.data_dir is not None:
            raise ValueError(
                "a comparison's runs each collect their own data: initial_data and "
                "data_dir do not apply (run train() for one run on given data)"
            )

    @classmethod
    def of(cls, **values: Any) -> CompareOptions:
        """Options from keywords: this class's fields, and those of ``Budget`` and
        ``DataOptions`` by name (each into its part; an unknown one is an error)."""
        parts = {"budget": _field_names(Budget), "data": _field_names(DataOptions)}
        unknown = set(values) - _field_names(cls) - set().union(*parts.values())
        if unknown:
            raise TypeError(f"unexpected comparison option(s): {', '.join(sorted(unknown))}")
        own = {k: v for k, v in values.items() if k in _field_names(cls)}
        base = cls(**own)
        budget = {k: v for k, v in values.items() if k in parts["budget"]}
        data = {k: v for k, v in values.items() if k in parts["data"]}
        return replace(
            base,
            budget=replace(base.budget, **budget) if budget else base.budget,
            data=replace(base.data, **data) if data else base.data,
        )


def _field_names(cls) -> set[str]:
    return {f.name for f in fields(cls) if f.init}


def gridworld_comparison(
    layouts: Sequence[int],
    methods: Sequence[Method] = DEFAULT_METHODS,
    *,
    options: CompareOptions | None = None,
    supervisor_options: dict | None = None,
    **option_values,
):
    """Every method on every layout; a pandas DataFrame, one row per iteration.

    Options as :class:`CompareOptions` (or as keywords, :meth:`CompareOptions.of`); runs
    are tracked as
    ``compare/layout-<seed>/<method>`` (``compare``: ``options.tracking_name``).
    ``supervisor_options`` go to each layout's supervisor (``value_iteration="authors"``).
    """
    options = _options(options, option_values)
    grid = DOMAINS["gridworld"]  # (its setting checks the options before it solves)
    cells = (
        ({"layout": int(layout)}, grid.setting(int(layout), supervisor_options), options.seed)
        for layout in layouts
    )
    return _run(cells, methods, options, lambda c: f"layout-{c['layout']}")


def comparison(
    setting: Setting,
    trials: int,
    methods: Sequence[Method] = DEFAULT_METHODS,
    *,
    name: str = "env",
    options: CompareOptions | None = None,
    **option_values,
):
    """Every method on one env and supervisor, ``trials`` times (root seed ``seed + trial``).

    Runs are tracked as ``compare/<name>/trial-<k>/<method>`` (``compare``:
    ``options.tracking_name``).
    """
    options = _options(options, option_values)
    cells = (({"trial": k}, setting, options.seed + k) for k in range(trials))
    return _run(cells, methods, options, lambda c: f"{name}/trial-{c['trial']}")


def _options(options: CompareOptions | None, values: dict) -> CompareOptions:
    if options is not None and values:
        raise TypeError(f"give options= or its fields as keywords, not both: {sorted(values)}")
    return options or CompareOptions.of(**values)


def _check_methods(methods: Sequence[Method], setting: Setting) -> None:
    """Before any run: each method fits the env's action space (a wrong noise family is
    named now, not after the methods before it have run), and no two share a name (the
    rows are grouped by it)."""
    env = setting.make_env()
    try:
        space = env.action_space
    finally:
        env.close()
    seen: dict[str, Method] = {}
    for method in methods:
        method.for_action_space(space)
        if method.name in seen:
            raise ValueError(
                f"methods {seen[method.name]!r} and {method!r} share the name "
                f"{method.name!r}, by which the comparison groups its rows: compare them "
                "in separate calls"
            )
        seen[method.name] = method


def _run(cells: Iterable[tuple[dict, Setting, int]], methods, options: CompareOptions, where):
    import pandas as pd

    rows = []
    with BackendReuse(options.backend) as reuse:  # (one pool per setting, not per run)
        for index, (columns, setting, seed) in enumerate(cells):
            if index == 0:
                _check_methods(methods, setting)
            backend = reuse.backend(setting)
            for method in methods:
                config = _trial_config(options, setting, method, seed, where(columns))
                rows += _tracked_run(options, replace(config, backend=backend), columns, where)
    return pd.DataFrame(rows)


def _tracked_run(options: CompareOptions, config: RunConfig, columns: dict, where) -> list:
    """One run of a comparison, tracked; its rows (also handed to ``on_rows``)."""
    method = config.method
    name = f"{options.tracking_name}/{where(columns)}/{method.name}"
    tracked_config = {**columns, **config.tracked_config(), **_learner_named(options)}
    with tracked(options.tracking, name, tracked_config) as callbacks:
        run = train(config, callbacks=callbacks)
    rule = {"normalization": run.normalization}
    done = [{**columns, "method": method.name, **rule, **asdict(r)} for r in run.history]
    if options.on_rows is not None:
        options.on_rows(done)
    if options.on_cell is not None:
        options.on_cell()
    return done


def _run_checkpoint(options: CompareOptions, where: str, method: Method):
    """One run's checkpoint directory in ``options.checkpoint`` (None without one); the
    method's name made a plain directory name."""
    if options.checkpoint is None:
        return None
    return Path(options.checkpoint) / where / re.sub(r"[^\w.=+-]+", "_", method.name).strip("_")


def _trial_config(options: CompareOptions, setting, method: Method, seed: int, where: str):
    """One trial's run: ``method`` on ``setting`` with the comparison's options."""
    return RunConfig(
        setting.make_env,
        setting.supervisor,
        make_learner(options.learner, **dict(options.learner_options)),
        method,
        options.budget,
        options.data,
        options.backend or BackendConfig(),
        Persistence(checkpoint=_run_checkpoint(options, where, method)),
        options.normalization,
        seed,
    )


def _learner_named(options: CompareOptions) -> dict:
    """The learner as the comparison names it (for its trackers)."""
    learner = options.learner if isinstance(options.learner, str) else repr(options.learner)
    return {"learner": learner, **{f"learner.{k}": v for k, v in options.learner_options}}


def _sem(values) -> float:
    """The standard error of the mean, over the defined values (as pandas' mean is)."""
    values = np.asarray(values, dtype=float)
    values = values[~np.isnan(values)]
    return float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else np.nan


def summarise(frame):
    """The last iteration of each method: mean and standard error over layouts (trials).

    A table whose runs normalised their rewards by different rules (``"auto"`` chose the
    random baseline where a supervisor's return was <= 0) gets a warning: its means mix
    two scales.
    """
    if "normalization" in frame and frame["normalization"].nunique() > 1:
        import warnings

        counts = frame.groupby("normalization")["method"].size().to_dict()
        warnings.warn(
            f"the runs normalised rewards by different rules ({counts} rows): pass "
            "normalization='supervisor' or 'random' (--normalization) to compare like with like",
            RuntimeWarning,
            stacklevel=2,
        )
    last = frame[frame["iteration"] == frame["iteration"].max()]
    undefined = last[last["normalized_reward"].isna()]
    if len(undefined):
        import warnings

        counts = undefined.groupby("method", sort=False).size().to_dict()
        warnings.warn(
            f"{len(undefined)} of {len(last)} runs have no normalised reward (a supervisor "
            f"no better than random: {counts}); each mean and s.e. is over the others, "
            "counted in 'runs'",
            RuntimeWarning,
            stacklevel=2,
        )
    order = list(dict.fromkeys(frame["method"]))
    grouped = last.groupby("method", sort=False)
    summary = grouped.agg(
        demonstrations=("demonstrations", "first"),
        extra_rollouts=("extra_rollouts", "first"),
        runs=("normalized_reward", "count"),
        normalized_reward=("normalized_reward", "mean"),
        sem=("normalized_reward", _sem),
        surrogate_loss_rate=("surrogate_loss_rate", "mean"),
        epsilon=("epsilon", "mean"),
        **({"noise_trace": ("noise_trace", "mean")} if "noise_trace" in frame else {}),
    )
    return summary.loc[order]


def plot_comparison(frame, path: str | Path, title: str = "") -> list[Path]:
    """Normalised reward against demonstrations, mean and one standard error per method;
    written as PNG and SVG beside ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dartil.experiments.plots import save_figure

    figure, axes = plt.subplots(figsize=(6, 4))
    for method, rows in frame.groupby("method", sort=False):
        by = rows.groupby("iteration")
        x = by["demonstrations"].mean()
        mean = by["normalized_reward"].mean()
        sem = by["normalized_reward"].agg(_sem).fillna(0.0)
        axes.plot(x, mean, marker="o", label=method)
        axes.fill_between(x, mean - sem, mean + sem, alpha=0.2)
    axes.axhline(1.0, color="black", linestyle="--", linewidth=1, label="supervisor")
    axes.set_xlabel("demonstrations")
    axes.set_ylabel("normalised reward")
    axes.set_title(title)
    axes.legend(fontsize=8)
    figure.tight_layout()
    return save_figure(figure, path)
