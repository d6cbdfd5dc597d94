"""Continuous actions: Gaussian noise, the Sigma estimate, DART's Gaussian schedule,
regressors, and clear errors for the wrong kind of action space."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from sklearn.linear_model import Ridge

import dartil
from dartil.methods import Behavior, SurrogateEstimate
from dartil.noise import EpsilonGreedy, Gaussian, gaussian, validate_covariance
from dartil.rollout import Purpose, RolloutRequest, collect, episode_seeds
from dartil.supervisors import as_supervisor


class PointMass(gym.Env):
    """x' = x + 0.1 a in the plane, a in [-1, 1]^2, reward 1 - |x| per step, T = 20."""

    horizon = 20

    def __init__(self) -> None:
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.observation_space = spaces.Box(-10, 10, (2,), dtype=np.float32)
        self.x = np.zeros(2)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = self.np_random.uniform(-1, 1, 2), 0
        return self.x.astype(np.float32), {}

    def step(self, action):
        assert self.action_space.contains(np.asarray(action, dtype=np.float32))
        self.x = self.x + 0.1 * np.asarray(action, dtype=float)
        self.t += 1
        return self.x.astype(np.float32), 1.0 - float(np.abs(self.x).sum()), False, False, {}


def homing(observations, envs):
    """Steer to the origin, twice as hard as the bounds allow far away (clipped)."""
    return np.clip(-2.0 * np.asarray(observations, dtype=float), -1.0, 1.0)


class Offset:
    """A 'learner' that predicts the supervisor's action plus a constant."""

    def __init__(self, offset) -> None:
        self.offset = np.asarray(offset, dtype=float)

    def fit(self, X, y):
        return self

    def predict(self, X):
        return homing(X, None) + self.offset


def _collect(behavior, learner=None, count=4, seed=0):
    envs = [PointMass() for _ in range(count)]
    request = RolloutRequest(
        episode_seeds(seed, 1, Purpose.TRAIN, count),
        behavior,
        20,
        envs[0].action_space,
        learner=learner,
    )
    return collect(envs, as_supervisor(homing), request)


def test_gaussian_noise_has_the_asked_mean_and_covariance():
    sigma = np.array([[0.5, 0.2], [0.2, 0.3]])
    intended = np.tile([0.1, -0.2], (40_000, 1))
    n = len(intended)
    draws = gaussian(intended, sigma, np.random.default_rng(0))
    # Five standard errors: of a mean, sqrt(S_ii / n); of a covariance entry,
    # sqrt((S_ii S_jj + S_ij^2) / n).
    mean_error = 5 * np.sqrt(np.diag(sigma) / n)
    np.testing.assert_array_less(np.abs(draws.mean(axis=0) - [0.1, -0.2]), mean_error)
    cov_error = 5 * np.sqrt((np.outer(np.diag(sigma), np.diag(sigma)) + sigma**2) / n)
    np.testing.assert_array_less(np.abs(np.cov(draws.T) - sigma), cov_error)
    # A number is an isotropic variance, a vector a diagonal.
    iso = gaussian(np.zeros((n, 3)), 0.04, np.random.default_rng(1))
    np.testing.assert_allclose(iso.std(axis=0), 0.2, atol=5 * 0.2 / np.sqrt(2 * n))
    one = gaussian(np.zeros(2), [1.0, 0.0], np.random.default_rng(2))
    assert one.shape == (2,) and one[1] == 0.0


def test_gaussian_noise_is_clipped_to_the_bounds():
    draws = gaussian(np.full((5000, 2), 0.9), 1.0, np.random.default_rng(3), low=-1, high=1)
    assert draws.min() >= -1 and draws.max() <= 1
    # About P(N(0.9, 1) > 1) = 0.46 of the draws sit on the upper bound.
    at_top = np.mean(draws == 1.0)
    assert abs(at_top - 0.4602) < 5 * np.sqrt(0.46 * 0.54 / draws.size)


@pytest.mark.parametrize(
    ("covariance", "message"),
    [
        ([[1.0, 2.0], [2.0, 1.0]], "positive semi-definite"),
        ([[1.0, 0.5], [0.0, 1.0]], "symmetric"),
        ([[1.0, 0.0]], "square"),
        ([[np.nan, 0.0], [0.0, 1.0]], "finite"),
        (np.eye(3), "3 dimensions|3 x 3"),
    ],
)
def test_bad_covariances_are_named(covariance, message):
    with pytest.raises(ValueError, match=message):
        gaussian(np.zeros((2, 2)), covariance, np.random.default_rng(0))


def test_the_label_stays_the_noise_free_action():
    batch = _collect(Behavior(noise=Gaussian(np.eye(2) * 0.25)))
    np.testing.assert_array_equal(
        batch.labels, np.clip(-2.0 * batch.observations, -1, 1).astype(np.float32)
    )
    assert batch.labels.dtype == np.float32 and batch.labels.shape[1] == 2
    assert np.abs(batch.actions - batch.labels).mean() > 0.1  # the executed action is noisy
    assert batch.actions.min() >= -1 and batch.actions.max() <= 1
    clean = _collect(Behavior())
    np.testing.assert_array_equal(clean.actions, clean.labels)


def test_sigma_estimate_on_hand_made_rollouts():
    # Two rollouts: 2 steps with errors (1, 0), (1, 2); 1 step with error (0, 3). T = 4.
    outer = np.array(
        [np.outer([1, 0], [1, 0]) + np.outer([1, 2], [1, 2]), np.outer([0, 3], [0, 3])],
        dtype=float,
    )
    estimate = SurrogateEstimate(
        losses=np.array([1 + 5, 9.0]),
        lengths=np.array([2, 1]),
        horizon=4,
        error_outer=outer,
    )
    # mean over rollouts of (1 / T_c) sum_t e e^T: [[0.5, 0.5], [0.5, 5.5]], trace 6
    expected = ([[2, 2], [2, 4]] / np.float64(2) + np.array([[0, 0], [0, 9]])) / 2
    np.testing.assert_allclose(estimate.covariance, expected)
    assert estimate.j_hat == pytest.approx((4 * 6 / 2 + 4 * 9 / 1) / 2)
    dart = dartil.DART(covariance0=0.0).for_action_space(PointMass().action_space)
    step = dart.behavior(2, estimate)
    np.testing.assert_allclose(step.noise.covariance, expected)
    iso = dartil.DART(isotropic=True).for_action_space(PointMass().action_space)
    np.testing.assert_allclose(iso.behavior(2, estimate).noise.covariance, np.eye(2) * 6.0 / 2)
    budget = dartil.DART(trace_budget=2.0).for_action_space(PointMass().action_space)
    scaled = budget.behavior(2, estimate).noise.covariance
    np.testing.assert_allclose(scaled, 2.0 * expected / (4 * 6.0))
    assert np.trace(scaled) * 4 == pytest.approx(2.0)  # T tr(Sigma_alpha) = alpha


def test_sigma_estimate_from_rollouts():
    # A learner off by a constant e errs by e, except where its action is clipped at the
    # bounds: J and Sigma compare the actions as executed. Sigma = mean over rollouts of
    # (1/T) sum_t e_t e_t^T, computed here by hand from the batch.
    offset = np.array([0.1, -0.2])
    batch = _collect(Behavior(), Offset(offset))
    errors = np.clip(batch.labels + offset, -1, 1) - batch.labels
    assert np.any(errors != offset.astype(np.float32))  # some steps are clipped
    outer = np.einsum("ni,nj->nij", errors, errors)
    by_episode = [outer[batch.episodes == e].sum(axis=0) / 20 for e in range(4)]
    estimate = SurrogateEstimate.of(batch, 20)
    np.testing.assert_allclose(estimate.covariance, np.mean(by_episode, axis=0), atol=1e-6)
    squared = (errors**2).sum(axis=1)
    np.testing.assert_allclose(
        batch.losses, [squared[batch.episodes == e].sum() for e in range(4)], rtol=1e-5
    )  # J = sum |e|^2 of the executed actions
    exact = _collect(Behavior(), Offset([0.0, 0.0]))
    exact_estimate = SurrogateEstimate.of(exact, 20)
    np.testing.assert_array_equal(exact_estimate.covariance, np.zeros((2, 2)))


def _train(method, learner=None, seed=0, **kwargs):
    return dartil.train(
        PointMass,
        homing,
        Ridge() if learner is None else learner,
        method,
        iterations=3,
        batch_size=3,
        eval_rollouts=3,
        seed=seed,
        **kwargs,
    )


def test_gaussian_dart_trains_and_repeats():
    run = _train(dartil.DART(estimation_rollouts=2))
    history = run.history_frame()
    # Sigma_0 = 0 for iterations 0 and 1, then estimated from the learner's errors.
    assert list(history["noise_trace"][:2]) == [0.0, 0.0]
    assert (history["noise_trace"][2:] > 0).all()
    assert list(history["extra_rollouts"]) == [0, 2, 4, 4]
    assert history["estimated_loss"][1:3].notna().all()
    assert run.method.continuous and run.method.name == "DART(Gaussian, C=2)"
    assert _train(dartil.DART(estimation_rollouts=2)).history == run.history
    assert _train(dartil.DART(estimation_rollouts=2), seed=1).history != run.history
    # The estimation rollouts are the noisy supervisor's and stay out of the data.
    assert len(run.data) == 20 * (1 + 3 * 3)


@pytest.mark.parametrize(
    "method",
    [
        dartil.BehaviorCloning(),
        dartil.DAgger(),
        dartil.Mixture(),
        dartil.FixedNoise(covariance=0.1),
    ],
)
def test_the_other_methods_work_with_regressors(method):
    run = _train(method)
    assert len(run.history) == 4 and np.isfinite(run.history[-1].reward)
    # Ridge on this linear supervisor (clipped) ends close to it.
    assert run.history[-1].surrogate_loss_rate < 0.1


def test_wrong_action_spaces_get_clear_errors(make_grid, grid_supervisor):
    with pytest.raises(ValueError, match="epsilon-greedy noise, which needs a discrete"):
        _train(dartil.FixedNoise(0.3))
    with pytest.raises(ValueError, match="epsilon-greedy noise, which needs a discrete"):
        _train(dartil.DART(0.5))
    with pytest.raises(ValueError, match="Gaussian noise, which needs a continuous"):
        dartil.train(
            make_grid,
            grid_supervisor,
            Ridge(),
            dartil.FixedNoise(covariance=0.1),
            iterations=1,
            batch_size=1,
        )
    with pytest.raises(ValueError, match="Gaussian noise, which needs a continuous"):
        dartil.train(
            make_grid,
            grid_supervisor,
            Ridge(),
            dartil.DART(isotropic=True),
            iterations=1,
            batch_size=1,
        )
    with pytest.raises(ValueError, match="needs a discrete action space"):
        _collect(Behavior(noise=EpsilonGreedy(0.2)))
    with pytest.raises(ValueError, match="not both"):
        dartil.FixedNoise(0.1, covariance=0.1)
    with pytest.raises(ValueError, match="not both"):
        dartil.DART(0.5, covariance0=0.1)
    with pytest.raises(ValueError, match="trace_budget must be a positive number"):
        dartil.DART(trace_budget=-1.0)
    with pytest.raises(ValueError, match="the actions have 2 dimensions"):
        _train(dartil.FixedNoise(covariance=np.eye(3)))


def test_a_supervisor_with_the_wrong_action_shape_is_named():
    with pytest.raises(ValueError, match=r"supervisor returned actions of shape \(4, 3\)"):
        collect(
            [PointMass() for _ in range(4)],
            as_supervisor(lambda obs, envs: np.zeros((len(obs), 3))),
            RolloutRequest(
                episode_seeds(0, 1, Purpose.TRAIN, 4), Behavior(), 5, PointMass().action_space
            ),
        )


def test_validate_covariance_expands_numbers_and_vectors():
    np.testing.assert_array_equal(validate_covariance(0.5, 2), np.eye(2) * 0.5)
    np.testing.assert_array_equal(validate_covariance([1.0, 2.0]), np.diag([1.0, 2.0]))
    with pytest.raises(ValueError, match="dimension is needed"):
        validate_covariance(0.5)
    assert not validate_covariance(0.5, 2).flags.writeable


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")
def test_scikit_learn_mlp_regressor_learns_the_supervisor():
    from sklearn.neural_network import MLPRegressor

    run = _train(
        dartil.DAgger(), MLPRegressor(hidden_layer_sizes=(16,), max_iter=300, random_state=0)
    )
    assert run.history[-1].surrogate_loss_rate < run.history[0].surrogate_loss_rate
    assert run.learner.predict(np.zeros((1, 2))).shape == (1, 2)


def test_a_classifier_on_a_box_env_is_refused_before_any_work():
    from sklearn.svm import LinearSVC

    calls = []

    def supervisor(observations, envs):
        calls.append(len(observations))
        return np.zeros((len(observations), 1), dtype=np.float32)

    with pytest.raises(
        ValueError, match=r"is a classifier.*needs a regressor \(e\.g\. 'torch-mlp'"
    ):
        dartil.train(
            "Pendulum-v1",
            supervisor,
            LinearSVC(),
            dartil.BehaviorCloning(),
            iterations=1,
            batch_size=1,
        )
    assert calls == []  # refused before any rollout asked the supervisor
