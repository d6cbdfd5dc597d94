"""The paper's claims about each figure, set against a run's results.

Each claim is computed from the tidy results table of :mod:`dartil.experiments.runner`
at the *last iteration* of each line (mean over environments), the value the paper's
sentences refer to ("converges to", "ends").
"""

from __future__ import annotations

from dataclasses import dataclass

from dartil.experiments.plots import curves, final_summary, supervisor_level

__all__ = ["Claim", "best_fixed_epsilon", "claims", "demonstrations_to_match"]


@dataclass(frozen=True)
class Claim:
    """One sentence of the paper, its number, and what this run measured."""

    claim: str
    paper: str
    measured: str


def _final(summary, panel: str, method: str) -> float:
    rows = summary[(summary["panel"] == panel) & (summary["method"] == method)]
    if rows.empty:
        raise KeyError(f"no line {method!r} in panel {panel!r}")
    return float(rows["mean"].iloc[0])


def best_fixed_epsilon(frame, panel: str) -> tuple[float, float, float]:
    """(best eps, its final normalised reward, the learner's J/T there) in a fixed-eps panel."""
    summary = final_summary(frame)
    rows = summary[summary["panel"] == panel]
    best = rows.loc[rows["mean"].idxmax()]
    return float(best["epsilon"]), float(best["mean"]), float(best["surrogate_loss_rate"])


def _fig1(frame) -> list[Claim]:
    s = final_summary(frame)
    small, large = "M = 10", "M = 20"
    dagger_drop = _final(s, small, "DAgger") - _final(s, large, "DAgger")
    dart_drop = _final(s, small, "DART eps0=0.5") - _final(s, large, "DART eps0=0.5")
    return [
        Claim(
            "From M = 10 to M = 20, DAgger degrades and DART does not",
            "DAgger drops, DART about level",
            f"DAgger {dagger_drop:+.2f} lower at M = 20, DART (eps0 0.5) {dart_drop:+.2f} lower",
        ),
        Claim(
            "Supervised learning does poorly (M = 20)",
            "lowest line",
            f"{_final(s, large, 'Supervised'):.2f}",
        ),
        Claim(
            "50/50 is worse than DAgger and DART (M = 20)",
            "50/50 below both",
            f"50/50 {_final(s, large, '50/50'):.2f}, DAgger {_final(s, large, 'DAgger'):.2f}, "
            f"DART {_final(s, large, 'DART eps0=0.5'):.2f}",
        ),
    ]


def _fig2(frame) -> list[Claim]:
    s = final_summary(frame)
    fixed, adaptive = "A: fixed eps", "B: DART from eps0"
    best_eps, best_value, _ = best_fixed_epsilon(frame, fixed)
    dart_05 = _final(s, adaptive, "eps0=0.5")
    return [
        Claim("Fixed eps = 0.8", "0.25", f"{_final(s, fixed, 'eps=0.8'):.2f}"),
        Claim(
            "DART started at eps0 = 0.8 converges to",
            "0.61",
            f"{_final(s, adaptive, 'eps0=0.8'):.2f}",
        ),
        Claim(
            "The best fixed eps, and how far it ends above DART (eps0 = 0.5)",
            "eps = 0.5, about 0.1 above",
            f"eps = {best_eps:g}, {best_value - dart_05:+.2f}",
        ),
    ]


def _fig5(frame) -> list[Claim]:
    svm_eps, _, svm_j = best_fixed_epsilon(frame, "A: LinearSVC")
    tree_eps, _, tree_j = best_fixed_epsilon(frame, "B: decision tree, depth 4")
    return [
        Claim("LinearSVC: best fixed eps", "0.5-0.6", f"{svm_eps:g}"),
        Claim("LinearSVC: surrogate loss J/T at it", "about 0.2", f"{svm_j:.2f}"),
        Claim("Depth-4 tree: best fixed eps", "0.1-0.2", f"{tree_eps:g}"),
        Claim("Depth-4 tree: surrogate loss J/T at it", "about 0.04", f"{tree_j:.2f}"),
    ]


def demonstrations_to_match(frame, method: str, target: str, metric: str = "reward"):
    """(x where ``method``'s mean first reaches ``target``'s final mean, ``target``'s final x).

    The first x is None when ``method`` never reaches it. Used for the paper's "DART
    matches DAgger's final performance with 75% fewer demonstrations" (x includes DART's
    extra rollouts in Fig. 4).
    """
    table = curves(frame, metric)
    line = table[table["method"] == method].sort_values("iteration")
    goal = table[table["method"] == target].sort_values("iteration").iloc[-1]
    reached = line[line["mean"] >= goal["mean"]]
    first = float(reached["x"].iloc[0]) if not reached.empty else None
    return first, float(goal["x"])


def _fig4(frame) -> list[Claim]:
    s = final_summary(frame, "reward")
    panel = s["panel"].iloc[0]
    half = next(m for m in s["method"] if m.startswith("DAgger-"))
    first, dagger_x = demonstrations_to_match(frame, "DART", "DAgger")
    if first is None:
        matched = f"not reached (DAgger's final at {dagger_x:.0f})"
    else:
        share = first / dagger_x
        change = f"{1 - share:.0%} fewer" if share <= 1 else f"{share - 1:.0%} more"
        matched = f"{first:.0f} of DAgger's {dagger_x:.0f}: {share:.0%} ({change})"
    supervisor = supervisor_level(frame, panel)
    return [
        Claim(
            "DART reaches DAgger's final distance with a fraction of its demonstrations",
            "25% (75% fewer)",
            matched,
        ),
        Claim(
            "Final steps before a crash: DART, DAgger, 50/50, Supervised",
            "DART >= DAgger > 50/50, Supervised",
            ", ".join(
                f"{m} {_final(s, panel, m):.1f}" for m in ("DART", "DAgger", "50/50", "Supervised")
            ),
        ),
        Claim(
            f"Smaller batches help DAgger: {half} against DAgger",
            "DAgger-50 above DAgger",
            f"{half} {_final(s, panel, half):.1f}, DAgger {_final(s, panel, 'DAgger'):.1f}",
        ),
        Claim("The supervisor's steps before a crash", "about 70", f"{supervisor:.1f}"),
    ]


_CLAIMS = {"fig1": _fig1, "fig2": _fig2, "fig4": _fig4, "fig5": _fig5}


def claims(frame, figure: str) -> list[Claim]:
    """The paper's claims about ``figure`` with this run's numbers (empty if none apply)."""
    try:
        return _CLAIMS[figure](frame) if figure in _CLAIMS else []
    except KeyError:
        return []  # a trimmed spec (say, a quick fig2 without eps 0.8) lacks a line
