"""A short comparison of the methods on random Grid Worlds (``dartil compare``).

Each (layout, method) cell is one :func:`dartil.train` run on the Grid World drawn from
that ``layout_seed``, with the value-iteration supervisor of that layout; the result is a
tidy table with one row per (layout, method, iteration).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict

import numpy as np

from dartil.backends import BackendConfig
from dartil.experiments.domains import DOMAINS
from dartil.learners import named_learner
from dartil.methods import DART, BehaviorCloning, DAgger, FixedNoise, Method, Mixture
from dartil.tracking import TrackingConfig
from dartil.train import train

__all__ = ["DEFAULT_METHODS", "gridworld_comparison", "summarise"]

#: The paper's methods, as ``dartil compare`` runs them.
DEFAULT_METHODS: tuple[Method, ...] = (
    BehaviorCloning(),
    DAgger(),
    Mixture(0.5),
    FixedNoise(0.5),
    DART(epsilon0=0.5),
)


def gridworld_comparison(
    layouts: Sequence[int],
    methods: Sequence[Method] = DEFAULT_METHODS,
    *,
    learner: str = "linear-svc",
    iterations: int = 6,
    batch_size: int = 20,
    eval_rollouts: int = 20,
    seed: int = 0,
    on_cell: Callable[[], None] | None = None,
    backend: BackendConfig | None = None,
    tracking: TrackingConfig | None = None,
):
    """Run every method on every layout; a pandas DataFrame, one row per iteration.

    ``backend`` (where rollouts run) goes to :func:`dartil.train`; with ``tracking``
    each run has trackers named ``compare/layout-<seed>/<method>``.
    """
    import pandas as pd

    rows = []
    for layout in layouts:
        setting = DOMAINS["gridworld"].setting(int(layout))
        for method in methods:
            name = f"compare/layout-{int(layout)}/{method.name}"
            trackers = tracking.open(name, {"layout": int(layout)}) if tracking else []
            try:
                run = train(
                    setting.make_env,
                    setting.supervisor,
                    named_learner(learner),
                    method,
                    iterations=iterations,
                    batch_size=batch_size,
                    eval_rollouts=eval_rollouts,
                    seed=seed,
                    backend=BackendConfig() if backend is None else backend,
                    callbacks=trackers,
                )
            finally:
                for tracker in trackers:
                    tracker.close()
            rows += [
                {"layout": int(layout), "method": method.name, **asdict(record)}
                for record in run.history
            ]
            if on_cell is not None:
                on_cell()
    return pd.DataFrame(rows)


def summarise(frame):
    """The last iteration of each method: mean and standard error over layouts."""
    last = frame[frame["iteration"] == frame["iteration"].max()]
    order = list(dict.fromkeys(frame["method"]))
    grouped = last.groupby("method", sort=False)
    summary = grouped.agg(
        demonstrations=("demonstrations", "first"),
        extra_rollouts=("extra_rollouts", "first"),
        normalized_reward=("normalized_reward", "mean"),
        sem=(
            "normalized_reward",
            lambda x: float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan"),
        ),
        surrogate_loss_rate=("surrogate_loss_rate", "mean"),
        epsilon=("epsilon", "mean"),
    )
    return summary.loc[order]
