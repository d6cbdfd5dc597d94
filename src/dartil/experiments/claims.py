"""The paper's claims about each figure, set against a run's results.

Each claim is computed from the tidy results table of :mod:`dartil.experiments.runner`
at the *last iteration* of each line (mean over environments), the value the paper's
sentences refer to ("converges to", "ends").
"""

from __future__ import annotations

from dataclasses import dataclass

from dartil.experiments.plots import curves, final_summary, supervisor_level
from dartil.experiments.specs import RUNNING_MEAN, FigureSpec, MethodSpec, Panel

__all__ = ["Claim", "best_fixed_epsilon", "claims", "demonstrations_to_match"]


@dataclass(frozen=True)
class Claim:
    """One sentence of the paper, its number, and what this run measured."""

    claim: str
    paper: str
    measured: str


def _final(summary, panel: Panel, line: MethodSpec) -> float:
    """The final mean of ``line`` in ``panel`` (the table names lines by their labels)."""
    rows = summary[(summary["panel"] == panel.name) & (summary["method"] == line.label)]
    if rows.empty:
        raise KeyError(f"no line {line.label!r} in panel {panel.name!r}")
    return float(rows["mean"].iloc[0])


def best_fixed_epsilon(frame, panel: str) -> tuple[float, float, float]:
    """(best eps, its final normalised reward, the learner's J/T there) in a fixed-eps panel."""
    summary = final_summary(frame)
    rows = summary[summary["panel"] == panel]
    if rows.empty:
        raise KeyError(f"no finished line in panel {panel!r}")
    best = rows.loc[rows["mean"].idxmax()]
    return float(best["epsilon"]), float(best["mean"]), float(best["surrogate_loss_rate"])


def _change(drop: float) -> str:
    """A drop from M = 10 to M = 20 in words: ``0.45 lower`` or ``0.16 higher``."""
    return f"{abs(drop):.2f} {'lower' if drop >= 0 else 'higher'}"


def _fig1(frame, spec: FigureSpec) -> list[Claim]:
    s = final_summary(frame)
    small, large = spec.panel(batch_size=10), spec.panel(batch_size=20)

    def final(panel: Panel, method: str, **params) -> float:
        return _final(s, panel, panel.line(method, **params))

    dagger_drop = final(small, "dagger") - final(large, "dagger")
    dart_drop = final(small, "dart", epsilon0=0.5) - final(large, "dart", epsilon0=0.5)
    return [
        Claim(
            "From M = 10 to M = 20, DAgger degrades and DART does not",
            "DAgger drops, DART about level",
            f"DAgger {_change(dagger_drop)} at M = 20, DART (eps0 0.5) {_change(dart_drop)}",
        ),
        Claim(
            "Supervised learning does poorly (M = 20)", "lowest line", f"{final(large, 'bc'):.2f}"
        ),
        Claim(
            "50/50 is worse than DAgger and DART (M = 20)",
            "50/50 below both",
            f"50/50 {final(large, 'mixture', beta=0.5):.2f}, DAgger {final(large, 'dagger'):.2f}, "
            f"DART {final(large, 'dart', epsilon0=0.5):.2f}",
        ),
        *(_at_equal_demonstrations(frame, small, large, x) for x in (61, 121)),
    ]


def _at_equal_demonstrations(frame, small: Panel, large: Panel, x: int) -> Claim:
    """DAgger and DART (eps0 = 0.5) at M = 10 and M = 20 after the same x demonstrations."""
    table = curves(frame)

    def at(panel: Panel, method: str, **params) -> str:
        line = panel.line(method, **params)
        rows = table[
            (table["panel"] == panel.name) & (table["method"] == line.label) & (table["x"] == x)
        ]
        if rows.empty:
            return "n/a"
        return f"{rows['mean'].iloc[0]:.2f} +- {rows['sem'].iloc[0]:.2f}"

    return Claim(
        f"At {x} demonstrations: DAgger degrades from M = 10 to M = 20, DART does not",
        "DAgger drops, DART about level",
        f"DAgger {at(small, 'dagger')} -> {at(large, 'dagger')}; DART "
        f"{at(small, 'dart', epsilon0=0.5)} -> {at(large, 'dart', epsilon0=0.5)}",
    )


def _fig2(frame, spec: FigureSpec) -> list[Claim]:
    s = final_summary(frame)

    def final(method: str, **params) -> float:
        return _final(s, *spec.line(method, **params))

    fixed, _ = spec.line("fixed", epsilon=0.8)
    best_eps, best_value, _ = best_fixed_epsilon(frame, fixed.name)
    return [
        Claim("Fixed eps = 0.8", "0.25", f"{final('fixed', epsilon=0.8):.2f}"),
        Claim(
            "DART started at eps0 = 0.8 converges to", "0.61", f"{final('dart', epsilon0=0.8):.2f}"
        ),
        Claim(
            "The best fixed eps, and how far it ends above DART (eps0 = 0.5)",
            "eps = 0.5, about 0.1 above",
            f"eps = {best_eps:g}, {best_value - final('dart', epsilon0=0.5):+.2f}",
        ),
    ]


def _fig5(frame, spec: FigureSpec) -> list[Claim]:
    svm_eps, _, svm_j = best_fixed_epsilon(frame, spec.panel(learner="linear-svc").name)
    tree_eps, _, tree_j = best_fixed_epsilon(frame, spec.panel(learner="tree").name)
    return [
        Claim("LinearSVC: best fixed eps", "0.5-0.6", f"{svm_eps:g}"),
        Claim("LinearSVC: surrogate loss J/T at it", "about 0.2", f"{svm_j:.2f}"),
        Claim("Depth-4 tree: best fixed eps", "0.1-0.2", f"{tree_eps:g}"),
        Claim("Depth-4 tree: surrogate loss J/T at it", "about 0.04", f"{tree_j:.2f}"),
    ]


def demonstrations_to_match(frame, method: str, target: str, metric: str = "reward"):
    """(x where ``method``'s mean first reaches ``target``'s final mean, ``target``'s final x).

    ``method`` and ``target`` are line labels. The first x is None when ``method`` never
    reaches it. Used for the paper's "DART matches DAgger's final performance with 75%
    fewer demonstrations" (x includes DART's extra rollouts in Fig. 4).
    """
    table = curves(frame, metric)
    line = table[table["method"] == method].sort_values("iteration")
    targets = table[table["method"] == target].sort_values("iteration")
    if targets.empty:
        raise KeyError(f"no line {target!r}")
    goal = targets.iloc[-1]
    reached = line[line["mean"] >= goal["mean"]]
    first = float(reached["x"].iloc[0]) if not reached.empty else None
    return first, float(goal["x"])


def _fig4(frame, spec: FigureSpec) -> list[Claim]:
    table = curves(frame, "reward")
    panel = spec.panels[0]
    dart, dagger = panel.line("dart"), panel.line("dagger")
    half = next((m for m in panel.methods if m.method == "dagger" and m.batch_size), None)
    if half is None:
        raise KeyError("a DAgger line with its own batch size")  # a trimmed spec
    matched = _matched(frame, dart.label, dagger.label, "reward")

    def line(method: MethodSpec):
        rows = table[(table["panel"] == panel.name) & (table["method"] == method.label)]
        if rows.empty:
            raise KeyError(f"no line {method.label!r} in panel {panel.name!r}")
        return rows.sort_values("iteration")

    def value(row, loss: bool = False) -> str:
        text = f"{row['mean']:.1f}" + (f" +- {row['sem']:.1f}" if row["n"] > 1 else "")
        return text + (f" (J/T {row['surrogate_loss_rate']:.2f})" if loss else "")

    shown = (dart, dagger, panel.line("mixture"), panel.line("bc"))
    lines = {m.label: line(m) for m in (*shown, half)}
    finals = [f"{m.label} {value(lines[m.label].iloc[-1], loss=True)}" for m in shown]
    small = lines[half.label].iloc[-1]
    equal = lines[dagger.label][lines[dagger.label]["x"] == small["x"]]
    at_equal = value(equal.iloc[0]) if not equal.empty else "n/a"
    early = ", ".join(  # after the first batch: iteration 1
        f"{m.label} {value(lines[m.label].iloc[1]) if len(lines[m.label]) > 1 else 'n/a'}"
        for m in (dart, dagger)
    )
    fewest, most = int(table["n"].min()), int(table["n"].max())
    trials = f"{fewest}" if fewest == most else f"{fewest}-{most}"
    return [
        Claim(
            "DART reaches DAgger's final distance with a fraction of its demonstrations",
            "25% (75% fewer)",
            matched,
        ),
        Claim(
            "Final steps before a crash (mean +- s.e., the learner's J/T on its own rollouts): "
            "DART, DAgger, 50/50, Supervised",
            "DART >= DAgger > 50/50, Supervised",
            "; ".join(finals) + f" ({trials} trial{'s' * (most > 1)} each)",
        ),
        Claim(
            "DART is more robust early on: after the first batch",
            "DART above DAgger",
            early,
        ),
        Claim(
            f"Smaller batches help DAgger: {half.label} against DAgger at equal demonstrations",
            f"{half.label} above DAgger",
            f"at {small['x']:.0f}: {half.label} {value(small)}, DAgger {at_equal}",
        ),
        Claim(
            "The supervisor's steps before a crash",
            "about 70",
            f"{supervisor_level(frame, panel.name):.1f}",
        ),
        *_running_mean_claims(frame, spec, dart, dagger),
    ]


def _matched(frame, dart: str, dagger: str, metric: str) -> str:
    """Where DART's line first reaches DAgger's final value, in words."""
    first, dagger_x = demonstrations_to_match(frame, dart, dagger, metric)
    if first is None:
        return f"not reached (DAgger's final at {dagger_x:.0f})"
    share = first / dagger_x
    change = f"{1 - share:.0%} fewer" if share <= 1 else f"{share - 1:.0%} more"
    return f"{first:.0f} of DAgger's {dagger_x:.0f}: {share:.0%} ({change})"


def _running_mean_claims(frame, spec: FigureSpec, dart, dagger) -> list[Claim]:
    """The headline claim again on the running mean, where the spec reports it (the
    authors' driving script's view)."""
    metric = RUNNING_MEAN + "reward"
    if metric not in spec.metrics:
        return []
    return [
        Claim(
            "On the running mean (the authors' reported value): DART reaches DAgger's final",
            "25% (75% fewer)",
            _matched(frame, dart.label, dagger.label, metric),
        )
    ]


def _mean_se(values) -> str:
    values = [float(v) for v in values]
    if len(values) < 2:
        return f"{values[0]:.2f}" if values else "n/a"
    import numpy as np

    return f"{np.mean(values):.2f} +- {np.std(values, ddof=1) / np.sqrt(len(values)):.2f}"


def _mujoco(frame, spec: FigureSpec) -> list[Claim]:
    """The CoRL version's claims (its Sec. 6 and Fig. 4), for each task: the final
    normalised rewards, the behaviour policies' returns and the wall time per trial."""
    found = []
    for panel in spec.panels:
        found += _mujoco_task(frame[frame["panel"] == panel.name], panel)
    return found


def _mujoco_task(rows, panel: Panel) -> list[Claim]:
    finals = _finals(rows, panel)
    per_trial = _per_trial_seconds(rows)
    return [
        Claim(
            f"{panel.name}: DART about matches DAgger and beats BC; isotropic noise is "
            "worse (final normalised reward)",
            "DART ~ DAgger > BC, Isotropic",
            finals,
        ),
        Claim(
            f"{panel.name}: the learner's surrogate loss on its own rollouts (final, per "
            "step: the metric the paper's figure plots)",
            "(plotted, not stated)",
            _finals(rows, panel, "surrogate_loss_rate"),
        ),
        *_covariate_shift(rows, panel),
        _behavior_claim(rows, panel.name),
        Claim(
            f"{panel.name}: wall time per trial",
            "DART up to 3x faster than DAgger (Humanoid)",
            per_trial,
        ),
    ]


def _per_trial_seconds(rows) -> str:
    """Each line's mean seconds a trial: its compute (the time less the evaluations,
    ``compute_seconds``) where the cells measured it, else the whole wall time (cells
    written before dartil split it)."""
    column = "seconds"
    if "compute_seconds" in rows and rows["compute_seconds"].notna().all():
        column = "compute_seconds"
    seconds = rows.groupby(["method", "environment"], sort=False)[column].sum()
    methods = dict.fromkeys(seconds.index.get_level_values(0))
    text = ", ".join(f"{m} {seconds[m].mean():.0f} s" for m in methods)
    return text + (" (compute: less the evaluations)" if column != "seconds" else " (wall time)")


def _behavior_claim(rows, name: str) -> Claim:
    """What the behaviour policies earn against the noise-free expert: DART's noisy
    supervisor (after its first update) and the policies DAgger executes (from n = 1)."""
    return Claim(
        f"{name}: the behaviour policies' return against the expert's",
        "DART's noisy supervisor -5%; DAgger's executed policies -80%",
        f"DART {_behavior_share(rows, 'DART', 2)}; DAgger {_behavior_share(rows, 'DAgger', 1)}",
    )


def _behavior_share(rows, label: str, start: int) -> str:
    """How much less than the noise-free expert line ``label``'s behaviour policy earned
    from iteration ``start`` on, in percent, mean +- s.e. over the trials."""
    chosen = rows[(rows["method"] == label) & (rows["iteration"] >= start)]
    if chosen.empty:  # (no such line, or a run too short to reach ``start``)
        return "n/a"
    per_trial = chosen.groupby("environment").apply(
        lambda r: r["behaviour_return"].mean() / r["supervisor_return"].iloc[0] - 1.0,
        include_groups=False,
    )
    return _mean_se(per_trial * 100) + "%"


def _finals(rows, panel: Panel, metric: str = "normalized_reward") -> str:
    """Each line's final ``metric`` (its last iteration's), mean +- s.e. over the
    trials."""
    last = rows[rows["iteration"] == rows.groupby("method")["iteration"].transform("max")]
    return ", ".join(
        f"{m.label} {_mean_se(last.loc[last['method'] == m.label, metric])}" for m in panel.methods
    )


def _mujoco_random(frame, spec: FigureSpec) -> list[Claim]:
    """The appendix's comparison, per task: DART against fixed random covariances of
    three traces, by the final normalised reward and by what the noisy expert earns."""
    found = []
    for panel in spec.panels:
        rows = frame[frame["panel"] == panel.name]
        found.append(
            Claim(
                f"{panel.name}: DART's Sigma against a random one of a given trace (final "
                "normalised reward)",
                "DART above the random covariances",
                _finals(rows, panel),
            )
        )
        found.append(
            Claim(
                f"{panel.name}: the noisy expert's return against the noise-free one's "
                "(from n = 2, after DART's first update)",
                "(not stated)",
                ", ".join(f"{m.label} {_behavior_share(rows, m.label, 2)}" for m in panel.methods),
            )
        )
    return found


def _mujoco_caps(frame, spec: FigureSpec) -> list[Claim]:
    """Per change, BC's and DART's final normalised reward beside the protocol's: which
    change lifts the learners (issue 43)."""
    return [
        Claim(
            f"{panel.name} (final normalised reward)",
            "(not stated: what caps the learners near 0.6)",
            _finals(frame[frame["panel"] == panel.name], panel),
        )
        for panel in spec.panels
    ]


def _interactive(frame, spec: FigureSpec) -> list[Claim]:
    """The gated papers' own qualitative claims, per panel, and where DART stands: the
    final ``spec.metric``, supervisor-labelled steps and takeovers of each line."""
    found = []
    for panel in spec.panels:
        rows = frame[frame["panel"] == panel.name]
        last = rows[rows["iteration"] == rows.groupby("method")["iteration"].transform("max")]

        def final(label: str, column: str = spec.metric, rows=last) -> str:
            return _mean_se(rows.loc[rows["method"] == label, column])

        def mean(label: str, column: str, rows=last) -> float:
            return float(rows.loc[rows["method"] == label, column].mean())

        found += [
            Claim(
                f"{panel.name}: HG-DAgger beats DAgger and BC (final {spec.metric})",
                "HG-DAgger > DAgger, BC (Kelly et al. 2019, simulated and real driving)",
                ", ".join(f"{m} {final(m)}" for m in _labels(panel, "hg-dagger", "dagger", "bc")),
            ),
            Claim(
                f"{panel.name}: LazyDAgger's context switches against SafeDAgger's, at about "
                f"the same {spec.metric}",
                "60% fewer (Hoque et al. 2021, 3 continuous-control tasks)",
                _fewer(last, panel, mean, final),
            ),
            Claim(
                f"{panel.name}: SafeDAgger asks the supervisor less than DAgger at about "
                "its performance (final labelled steps; final metric)",
                "fewer queries, similar performance (Zhang & Cho 2017)",
                "; ".join(
                    f"{m} {mean(m, 'samples'):.0f} steps, {final(m)}"
                    for m in _labels(panel, "safe-dagger", "dagger")
                ),
            ),
            *_covariate_shift(rows, panel),
            Claim(
                f"{panel.name}: every line's final {spec.metric} (labelled steps, takeovers)",
                "(where DART stands among the gated family: not stated)",
                ", ".join(
                    f"{m.label} {final(m.label)} ({mean(m.label, 'samples'):.0f}, "
                    f"{mean(m.label, 'interventions'):.0f})"
                    for m in panel.methods
                ),
            ),
        ]
    return found


def _thrifty(frame, spec: FigureSpec) -> list[Claim]:
    """ThriftyDAgger's figure of its own, per panel: its final ``spec.metric``, labelled
    steps and takeovers (the gated figure's lines, same panels and trials, are in that
    figure's table)."""
    found = []
    for panel in spec.panels:
        rows = frame[frame["panel"] == panel.name]
        last = rows[rows["iteration"] == rows["iteration"].max()]
        found.append(
            Claim(
                f"{panel.name}: ThriftyDAgger's final {spec.metric} (labelled steps, takeovers)",
                "fewer interventions than the gated methods before it, at a similar "
                "success rate (Hoque et al. 2021)",
                f"{_mean_se(last[spec.metric])} ({last['samples'].mean():.0f}, "
                f"{last['interventions'].mean():.0f})",
            )
        )
    return found


def _covariate_shift(rows, panel: Panel) -> list[Claim]:
    """The learner's final loss on its own rollouts and on the supervisor's held-out
    ones, per line (where the figure measured the second: ``supervisor_rollouts``)."""
    if "supervisor_loss_rate" not in rows or rows["supervisor_loss_rate"].isna().all():
        return []
    return [
        Claim(
            f"{panel.name}: the learner's final loss per step on its own rollouts, then on "
            "the supervisor's (the covariate shift, Thm. 4.1)",
            "(not stated)",
            _finals(rows, panel, "surrogate_loss_rate")
            + "; on the supervisor's: "
            + _finals(rows, panel, "supervisor_loss_rate"),
        )
    ]


def _labels(panel: Panel, *methods: str) -> list[str]:
    """The label of the first line of each method in ``panel`` (a KeyError: none)."""
    found = []
    for method in methods:
        lines = [m.label for m in panel.methods if m.method == method]
        if not lines:
            raise KeyError(f"no {method} line in panel {panel.name!r}")
        found.append(lines[0])
    return found


def _fewer(last, panel: Panel, mean, final) -> str:
    """LazyDAgger's takeovers against SafeDAgger's: how many fewer, and their metrics."""
    lazy, safe = _labels(panel, "lazy-dagger", "safe-dagger")
    ours, theirs = mean(lazy, "interventions"), mean(safe, "interventions")
    share = "n/a"
    if theirs > 0:
        change = (1 - ours / theirs) * 100
        share = f"{abs(change):.0f}% {'fewer' if change >= 0 else 'more'}"
    return (
        f"{lazy} {ours:.0f}, {safe} {theirs:.0f} takeovers ({share}); "
        f"{lazy} {final(lazy)}, {safe} {final(safe)}"
    )


_CLAIMS = {
    "fig1": _fig1,
    "fig2": _fig2,
    "fig4": _fig4,
    "fig5": _fig5,
    "mujoco": _mujoco,
    "mujoco-random": _mujoco_random,
    "mujoco-caps": _mujoco_caps,
    "mujoco-caps-walker2d": _mujoco_caps,
    "interactive-gridworld": _interactive,
    "interactive-lunar": _interactive,
    "interactive-hopper": _interactive,
    "interactive-gridworld-thrifty": _thrifty,
    "interactive-lunar-thrifty": _thrifty,
    "interactive-hopper-thrifty": _thrifty,
}


def claims(frame, spec: FigureSpec) -> list[Claim]:
    """The paper's claims about ``spec``'s figure with this run's numbers (empty if none
    apply). Lines are found by their method and parameters in the spec."""
    try:
        return _CLAIMS[spec.name](frame, spec) if spec.name in _CLAIMS else []
    except (KeyError, IndexError):
        # A trimmed spec (say, a quick fig2 without eps 0.8) lacks a line, or a run in
        # progress has none of its cells finished yet.
        return []
