"""``dartil theory gridworld``: Theorem 5.1's bound against the gap it bounds.

For a learner fitted on one Grid World (behaviour cloning on supervisor demonstrations),
sweep eps and compute, exactly by dynamic programming on the Grid World's model,
E_theta d_eps, the bound T sqrt(1 - (E_theta d_eps)^2) and the gap
|E_theta J - E_{theta*, eps} J|; beside it the same gap measured on sampled rollouts.
The eps DART would choose is marked: the closed form E_theta J / T (Eq. 4) and the
maximiser of the sample estimate of Eq. 3 from DART's C learner rollouts.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dartil.experiments.domains import DOMAINS
from dartil.experiments.plots import save_figure
from dartil.learners import named_learner
from dartil.methods import Behavior, BehaviorCloning
from dartil.noise import EpsilonGreedy
from dartil.rollout import Purpose, RolloutRequest, collect, episode_seeds
from dartil.theory import best_epsilon, closed_form_epsilon, exact_quantities, noise_bound
from dartil.train import train

__all__ = ["gridworld_theory"]


def _row(epsilon: float, exact, T: int, learner_losses, noisy) -> dict:
    """One eps of the sweep: the bound, the exact gap and the sampled one, with its s.e."""
    rollouts = len(noisy)
    return {
        "epsilon": epsilon,
        "expected_d_epsilon": exact.d_epsilon,
        "bound": noise_bound(T, exact.d_epsilon),
        "exact_gap": abs(exact.learner_loss - exact.noisy_supervisor_loss),
        "sampled_gap": abs(learner_losses.mean() - noisy.mean()),
        # (the standard error of the two means' difference, the rollouts independent;
        # NaN from a single rollout)
        "sampled_gap_se": float(
            np.sqrt((learner_losses.var(ddof=1) + noisy.var(ddof=1)) / rollouts)
            if rollouts > 1
            else np.nan
        ),
        "learner_loss": exact.learner_loss,
        "noisy_supervisor_loss": exact.noisy_supervisor_loss,
    }


def gridworld_theory(
    layout_seed: int = 0,
    *,
    learner: str = "linear-svc",
    demonstrations: int = 20,
    rollouts: int = 100,
    estimation_rollouts: int = 5,
    epsilons: np.ndarray | None = None,
    seed: int = 0,
):
    """The sweep as a DataFrame (one row per eps) and DART's two choices of eps."""
    import pandas as pd

    setting = DOMAINS["gridworld"].setting(layout_seed)
    make_env, supervisor = setting.make_env, setting.supervisor
    grid = make_env().unwrapped
    run = train(
        make_env,
        supervisor,
        named_learner(learner),
        BehaviorCloning(),
        iterations=1,
        batch_size=demonstrations,
        initial_demonstrations=1,
        seed=seed,
    )
    cells = grid.state_coordinates(np.arange(grid.n_states))
    policy = np.asarray(run.learner.predict(cells), dtype=np.int64)
    model, T, k = supervisor.model, grid.horizon, supervisor.model.n_actions
    epsilons = np.round(np.linspace(0.0, (k - 1) / k, 41), 4) if epsilons is None else epsilons
    envs = [make_env() for _ in range(rollouts)]

    def sampled_loss(behavior: Behavior, purpose: Purpose, count: int, iteration: int):
        seeds = episode_seeds(seed, iteration, purpose, count)
        request = RolloutRequest(seeds, behavior, T, k, learner=run.learner, record=False)
        return collect(envs[:count], supervisor, request).losses

    learner_losses = sampled_loss(Behavior(beta=0.0), Purpose.EVALUATE, rollouts, 0)
    rows = []
    for index, epsilon in enumerate(epsilons):
        exact = exact_quantities(model, policy, supervisor.policy, float(epsilon), T)
        noisy = sampled_loss(
            Behavior(1.0, EpsilonGreedy(float(epsilon))), Purpose.TRAIN, rollouts, 1 + index
        )
        rows.append(_row(float(epsilon), exact, T, learner_losses, noisy))
    estimate = sampled_loss(Behavior(beta=0.0), Purpose.ESTIMATE, estimation_rollouts, 0)
    choices = {
        "closed form E J / T (Eq. 4)": closed_form_epsilon(rows[0]["learner_loss"], T),
        f"Eq. 3 maximiser, C = {estimation_rollouts}": best_epsilon(estimate, T, k),
    }
    for env_ in envs:
        env_.close()
    return pd.DataFrame(rows), choices


def plot_theory(frame, choices: dict, path: str | os.PathLike, title: str) -> list[Path]:
    """Draw the bound and the gaps against eps; PNG and SVG, written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6.4, 4.2))
    axis.plot(frame["epsilon"], frame["bound"], label="Theorem 5.1 bound T sqrt(1 - E d_eps^2)")
    axis.plot(frame["epsilon"], frame["exact_gap"], label="|E_theta J - E_theta*,eps J| (exact)")
    sampled = axis.plot(frame["epsilon"], frame["sampled_gap"], ls="--", label="the same, sampled")
    if "sampled_gap_se" in frame:  # (+- 2 standard errors of the sampled gap)
        band = 2 * frame["sampled_gap_se"]
        low, high = frame["sampled_gap"] - band, frame["sampled_gap"] + band
        axis.fill_between(frame["epsilon"], low, high, color=sampled[0].get_color(), alpha=0.15)
    for (name, value), style in zip(choices.items(), (":", "-."), strict=False):
        axis.axvline(
            value, color="black", ls=style, lw=1, label=f"DART's eps: {name} = {value:.2f}"
        )
    axis.set_xlabel("eps")
    axis.set_ylabel("steps")
    axis.set_title(title)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7)
    figure.tight_layout()
    return save_figure(figure, path)
