"""Which of Fig. 4's first points are a constant policy's.

    python benchmarks/fig4_first_policy.py [SPEC TABLE ...]

For each committed Fig. 4 run (its spec, and its cells' directory or its tidy table),
every discrete action held at every step is evaluated on the very episodes the runner
evaluates iteration 0 of each trial on (root seed ``spec.seed + trial``, the evaluation
purpose, ``spec.eval_rollouts`` episodes), and each cell's iteration-0 row is compared
with them: a row whose mean reward and (population) s.d. are one action's to 1e-9 is
that constant policy's. The rest of the row (the surrogate loss) then agrees too.
Without arguments: every committed Fig. 4 run with cells or a table.

Found 2026-12-25 (docs/fig4.md): at 300 x 300, under the text's protocol (one
demonstration, 100 samples) and the authors' (100 demonstrations, 9,670 samples), the
first learner of every method without noise always steers straight, the action of 94%
and 89% of those labels.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

import dartil  # noqa: F401  (registers the driving env)
from dartil.evaluation import evaluate_policy
from dartil.experiments.domains import DOMAINS
from dartil.experiments.specs import FigureSpec
from dartil.machine import summary

RESULTS = Path(__file__).resolve().parent.parent / "docs" / "results"
COMMITTED = (
    ("fig4-300-spec.json", "fig4-300/cells"),
    ("fig4-300-authors-spec.json", "fig4-300-authors/cells"),
    ("fig4-300-authors-direct-spec.json", "fig4-300-authors-direct/cells"),
    ("fig4-convolution-spec.json", "fig4-convolution/cells"),
    ("fig4-ablation-spec.json", "fig4-ablation-results.csv"),
    ("fig4-first-learner-spec.json", "fig4-first-learner/cells"),
)


class Constant:
    """A policy that plays ``action`` everywhere."""

    def __init__(self, action: int) -> None:
        self.action = action

    def act(self, observations, envs) -> np.ndarray:
        return np.full(len(observations), self.action, dtype=np.int64)


def table(path: Path) -> pd.DataFrame:
    """The rows of a cells' directory or of a tidy table."""
    files = sorted(path.glob("*.csv")) if path.is_dir() else [path]
    return pd.concat([pd.read_csv(file, comment="#") for file in files], ignore_index=True)


def constant_returns(spec: FigureSpec, panel, trial: int) -> list[tuple[float, float]]:
    """(mean, population s.d.) of each action held, on iteration 0's evaluation episodes
    of ``trial`` in ``panel``'s setting (:func:`dartil.evaluate_policy`'s episodes from
    the cell's root seed are the runner's)."""
    env_options, supervisor_options = spec.options_of(panel)
    setting = DOMAINS[spec.domain].setting(trial, supervisor_options, **env_options)
    probe = setting.make_env()
    actions = probe.action_space.n
    probe.close()
    found = []
    for action in range(actions):
        held = evaluate_policy(
            Constant(action), setting.make_env, spec.eval_rollouts, spec.seed + trial
        )
        found.append((held.mean, float(held.returns.std())))
    return found


def report(spec_path: Path, table_path: Path) -> None:
    spec = FigureSpec.from_dict(json.loads(spec_path.read_text()))
    rows = table(table_path)
    first = rows[rows.iteration == 0]
    print(f"\n{spec_path.name} ({table_path.relative_to(RESULTS.parent.parent)}):")
    held = 0
    for panel in spec.panels:
        in_panel = first[first.panel == panel.name]
        for trial in sorted(in_panel.environment.unique()):
            constants = constant_returns(spec, panel, int(trial))
            for row in in_panel[in_panel.environment == trial].itertuples():
                match = [
                    action
                    for action, (mean, sd) in enumerate(constants)
                    if abs(mean - row.reward) < 1e-9 and abs(sd - row.reward_std) < 1e-9
                ]
                held += bool(match)
                what = f"action {match[0]} held" if match else "not a constant policy's"
                print(
                    f"  {panel.name[:48]:48s} {row.method:10s} trial {trial}: "
                    f"{row.reward:6.2f} +- {row.reward_std:6.2f}  {what}"
                )
    print(f"  {held} of {len(first)} first points are a constant policy's")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="*", help="SPEC TABLE pairs (default: the committed)")
    args = parser.parse_args()
    if len(args.runs) % 2:
        parser.error(f"runs must be SPEC TABLE pairs, got {len(args.runs)} paths")
    pairs = [(Path(a), Path(b)) for a, b in zip(args.runs[::2], args.runs[1::2], strict=True)]
    pairs = pairs or [(RESULTS / s, RESULTS / t) for s, t in COMMITTED if (RESULTS / t).exists()]
    print(f"machine: {summary()}")
    for spec_path, table_path in pairs:
        report(spec_path.resolve(), table_path.resolve())


if __name__ == "__main__":
    main()
