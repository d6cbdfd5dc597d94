"""The published version's appendix baseline (issue 34): fixed noise of a random Sigma =
W^T W scaled to a trace, W drawn from each trial's seed; the ``mujoco-random`` figure and
its claims."""

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from sklearn.linear_model import Ridge
from tests.claim_rows import claim_rows

import dartil
from dartil.experiments.claims import claims
from dartil.experiments.specs import RANDOM_TRACES, figure_spec
from dartil.methods import FixedNoise, make_method
from dartil.noise import random_covariance

BOX = gym.spaces.Box(-1.0, 1.0, (3,))


def test_random_covariance_by_hand():
    # W from a known stream: Sigma = W^T W * (trace / tr(W^T W)).
    w = np.random.default_rng(5).standard_normal((3, 3))
    expected = w.T @ w * (0.5 / np.trace(w.T @ w))
    sigma = random_covariance(3, 0.5, np.random.default_rng(5))
    np.testing.assert_allclose(sigma, expected, rtol=1e-12)
    assert np.trace(sigma) == pytest.approx(0.5)
    assert np.linalg.eigvalsh(sigma).min() > 0  # (W is full rank almost surely)
    # In one dimension the only Sigma of trace t is t itself.
    assert random_covariance(1, 2.0, np.random.default_rng(0))[0, 0] == pytest.approx(2.0)


def test_random_covariance_is_spread_over_directions():
    # E[W^T W] = d I, so the mean of the normalised draws is near (t / d) I: over 2,000
    # draws each diagonal entry's mean is t/d within a few standard errors.
    rng = np.random.default_rng(1)
    draws = np.stack([random_covariance(3, 3.0, rng) for _ in range(2000)])
    mean = draws.mean(axis=0)
    se = draws.std(axis=0) / np.sqrt(len(draws))
    assert np.all(np.abs(mean - np.eye(3)) < 5 * se + 1e-12)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), "0.5", True])
def test_a_bad_random_trace_is_named(bad):
    with pytest.raises(ValueError, match="random_trace must be a positive number"):
        FixedNoise(random_trace=bad)


def test_random_trace_refuses_a_second_noise():
    with pytest.raises(ValueError, match="covariance or random_trace, not both"):
        FixedNoise(random_trace=0.5, covariance=1.0)
    with pytest.raises(ValueError, match="not both"):
        FixedNoise(random_trace=0.5, epsilon=0.2)
    with pytest.raises(ValueError, match="needs a continuous action space"):
        FixedNoise(random_trace=0.5).for_action_space(gym.spaces.Discrete(4))


def test_an_unbound_random_sigma_is_refused_rather_than_noise_free():
    with pytest.raises(RuntimeError, match=r"call for_action_space\(space, seed\) first"):
        FixedNoise(random_trace=0.5).behavior(0, None)
    bound = FixedNoise(random_trace=0.5).for_action_space(BOX, 0)
    assert bound.behavior(0, None).noise_trace == pytest.approx(0.5)


def test_the_seed_draws_sigma_one_per_trial():
    method = make_method("fixed", random_trace=0.5)
    assert method.name == "Fixed(random Sigma, tr=0.5)"
    first = method.for_action_space(BOX, 3).noise.covariance
    again = method.for_action_space(BOX, 3).noise.covariance
    other = method.for_action_space(BOX, 4).noise.covariance
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, other)
    assert np.trace(first) == pytest.approx(0.5) and np.trace(other) == pytest.approx(0.5)


class Drift(gym.Env):
    """x' = x + a in the plane, a in [-10, 10]^2 (never clipped here), from x = (1, -1);
    T = 10; reward -|x|."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,))
    action_space = gym.spaces.Box(-10.0, 10.0, (2,))
    horizon = 10

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = np.array([1.0, -1.0]), 0
        return self.x.copy(), {}

    def step(self, action):
        self.x, self.t = self.x + np.asarray(action, float), self.t + 1
        return self.x.copy(), -float(np.abs(self.x).sum()), False, self.t >= 10, {}


def _home(observations, envs):
    return -0.5 * np.asarray(observations, dtype=np.float32)


def _run(seed, batch_size=2):
    return dartil.train(
        Drift, _home, Ridge(), FixedNoise(random_trace=0.2), iterations=1,
        batch_size=batch_size, eval_rollouts=1, seed=seed,
    )  # fmt: skip


def test_a_run_injects_its_seeds_sigma_and_repeats():
    a, b = _run(0), _run(0)
    assert [r.noise_trace for r in a.history] == pytest.approx([0.2, 0.2])
    assert a.history == b.history
    np.testing.assert_array_equal(a.data.actions, b.data.actions)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_executed_deviations_have_the_trials_sigma(seed):
    # 100 episodes of T = 10 in the initial demonstration and the batch: 1,010 steps. The
    # executed action minus the label is N(0, Sigma); each entry of its sample covariance
    # has s.e. sqrt((s_ii s_jj + s_ij^2) / n): within 4 of them of this seed's Sigma, and
    # the other seed's Sigma is farther than that.
    run = _run(seed, batch_size=100)
    deviations = np.asarray(run.data.actions, float) - np.asarray(run.data.labels, float)
    n = len(deviations)
    measured = deviations.T @ deviations / n
    space = Drift.action_space
    sigma = FixedNoise(random_trace=0.2).for_action_space(space, seed).noise.covariance
    other = FixedNoise(random_trace=0.2).for_action_space(space, 1 - seed).noise.covariance
    se = np.sqrt((np.outer(np.diag(sigma), np.diag(sigma)) + sigma**2) / n)
    assert np.all(np.abs(measured - sigma) < 4 * se)
    assert np.any(np.abs(measured - other) > 4 * se)


def test_the_appendix_figure_is_darts_protocol_with_random_lines():
    main, appendix = figure_spec("mujoco", "quick"), figure_spec("mujoco-random", "quick")
    assert [m.label for m in appendix.panels[0].methods] == [
        "DART",
        *(f"Random tr={t:g}" for t in RANDOM_TRACES),
    ]
    dart = next(m for m in main.panels[0].methods if m.label == "DART")
    for ours, theirs in zip(appendix.panels, main.panels, strict=True):
        assert ours.methods[0] == dart  # the same DART: its cells equal the figure's
        assert (ours.env_options, ours.learner_options, ours.subsample) == (
            theirs.env_options,
            theirs.learner_options,
            theirs.subsample,
        )
    assert appendix.seed == main.seed and appendix.environments == main.environments


def test_the_appendix_claims_by_hand():
    spec = figure_spec("mujoco-random", "quick", tasks=("Hopper-v5",))
    lines = (
        ("DART", 0.85, 90.0),
        ("Random tr=0.005", 0.5, 99.0),
        ("Random tr=0.5", 0.4, 60.0),
        ("Random tr=5", 0.1, 10.0),
    )
    rows = claim_rows(lines, noisy_from=2)
    finals, returns = (c.measured for c in claims(pd.DataFrame(rows), spec))
    # Finals over the two trials: DART (0.85, 0.95) is 0.90 +- 0.05.
    assert finals.startswith("DART 0.90 +- 0.05, Random tr=0.005 0.55 +- 0.05")
    # From n = 2 the noisy expert earns 90, 99, 60 and 10 of 100.
    assert returns == (
        "DART -10.00 +- 0.00%, Random tr=0.005 -1.00 +- 0.00%, "
        "Random tr=0.5 -40.00 +- 0.00%, Random tr=5 -90.00 +- 0.00%"
    )
