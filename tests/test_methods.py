import gymnasium as gym
import numpy as np
import pytest

from dartil import DART, BehaviorCloning, DAgger, Exponential, FixedNoise, Indicator, Mixture
from dartil.methods import METHODS, Behavior, SurrogateEstimate, make_method
from dartil.noise import EpsilonGreedy

FIVE = gym.spaces.Discrete(5)


def test_dagger_indicator_schedule_is_the_default():
    dagger = DAgger()
    assert dagger.behavior(0, None) == Behavior(beta=1.0)
    assert [dagger.behavior(n, None).beta for n in range(1, 5)] == [0.0] * 4
    assert dagger.name == "DAgger"


def test_dagger_exponential_schedule():
    dagger = DAgger(beta=0.5)
    assert [dagger.behavior(n, None).beta for n in range(4)] == [1.0, 0.5, 0.25, 0.125]
    assert [Exponential(0.0)(n) for n in range(4)] == [Indicator()(n) for n in range(4)]
    custom = DAgger(beta=lambda n: 0.3)
    assert custom.behavior(2, None).beta == 0.3


def test_mixture_and_bc_and_fixed_noise():
    assert Mixture().behavior(0, None).beta == 1.0
    assert Mixture().behavior(3, None).beta == 0.5
    assert Mixture().name == "50/50"
    assert BehaviorCloning().behavior(4, None) == Behavior(1.0)
    assert FixedNoise(0.3).behavior(7, None) == Behavior(1.0, EpsilonGreedy(0.3))


def test_dart_update_by_hand_with_early_terminating_rollouts():
    # T = 70: rollout 1 ran the full 70 steps with J = 7; rollout 2 crashed after 35 steps
    # with J = 14, re-weighted to 70 * 14 / 35 = 28. J_hat = (7 + 28) / 2 = 17.5.
    estimate = SurrogateEstimate(np.array([7, 14]), np.array([70, 35]), horizon=70)
    assert estimate.j_hat == pytest.approx(17.5)
    dart = DART(epsilon0=0.4).for_action_space(FIVE)
    assert dart.behavior(2, estimate).epsilon == pytest.approx(0.25)


def test_dart_starts_from_epsilon0_and_clips_at_k_minus_one_over_k():
    dart = DART(epsilon0=0.4).for_action_space(FIVE)
    assert dart.behavior(0, None).epsilon == 0.4
    assert dart.behavior(1, None).epsilon == 0.4
    assert not dart.estimates_after(0) and dart.estimates_after(1)
    worst = SurrogateEstimate(np.array([70, 70]), np.array([70, 70]), horizon=70)
    assert dart.behavior(2, worst).epsilon == pytest.approx(0.8)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: FixedNoise(1.5), r"epsilon must be in \[0, 1\], got 1.5"),
        (lambda: DART(epsilon0=-0.1), r"epsilon0 must be in \[0, 1\], got -0.1"),
        (lambda: DART(estimation_rollouts=0), "estimation_rollouts must be a positive integer"),
        (lambda: Mixture(2.0), r"beta must be in \[0, 1\], got 2.0"),
        (lambda: DAgger(beta=1.5), r"beta must be in \[0, 1\], got 1.5"),
        (lambda: DAgger(beta=lambda n: 2.0).behavior(1, None), "beta .*n=1.* got 2.0"),
    ],
)
def test_bad_parameters(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_the_registry_builds_every_method_by_name():
    assert set(METHODS) == {"bc", "dagger", "mixture", "fixed", "dart"} | {
        "hg-dagger",
        "safe-dagger",
        "lazy-dagger",
        "ensemble-dagger",
        "thrifty-dagger",
    }
    assert make_method("dart", epsilon0=0.4) == DART(epsilon0=0.4)
    assert make_method("dagger", beta=0.5).name == "DAgger(beta=0.5)"
    assert make_method("mixture").name == "50/50"
    with pytest.raises(ValueError, match="method must be one of"):
        make_method("dagger2")
    with pytest.raises(ValueError, match="method 'bc': bad parameters"):
        make_method("bc", epsilon=0.1)


def test_dart_picks_its_noise_family_from_the_action_space():
    box = gym.spaces.Box(-1.0, 1.0, (2,))
    assert isinstance(DART().for_action_space(FIVE).noise, EpsilonGreedy)
    assert DART().for_action_space(FIVE).behavior(0, None).epsilon == 0.5
    gaussian = DART().for_action_space(box)
    assert gaussian.continuous and gaussian.behavior(1, None).noise_trace == 0.0
    # The learner alone estimates eps (Alg. 2); the noisy supervisor estimates Sigma.
    discrete = DART().for_action_space(FIVE)
    assert discrete.estimation_behavior(discrete.behavior(1, None)).beta == 0.0
    noisy = gaussian.behavior(1, None)
    assert gaussian.estimation_behavior(noisy) is noisy


def test_two_darts_that_differ_have_two_names():
    """compare groups its rows by name: what differs from DART's defaults is in it."""
    darts = [
        DART(),
        DART(0.5),
        DART(0.5, estimation_rollouts=3),
        DART(estimation_rollouts=2),
        DART(covariance0=0.1),
        DART(trace_budget=2.0),
        DART(covariance0=0.1, estimation_rollouts=2),
    ]
    names = [d.name for d in darts]
    assert len(set(names)) == len(names), names
    assert names[:4] == ["DART", "DART(eps0=0.5)", "DART(eps0=0.5, C=3)", "DART(C=2)"]
