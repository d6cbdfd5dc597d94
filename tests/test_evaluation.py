"""``dartil.evaluate_policy`` and ``dartil evaluate`` tell the truth (issue 45): train's
normalisation rules (a negative supervisor return is not a ratio), the training env's
options (its time limit), a strict-JSON policy card."""

import json
import math

import gymnasium as gym
import numpy as np
import pytest
from sklearn.linear_model import Ridge
from tests.forked_cli import DARTIL, run_cli

import dartil
from dartil.evaluation import evaluate_policy
from dartil.policy import load_policy


def swing_up(observations, envs):
    """Pendulum's torque against the angle and the velocity: better than random."""
    cos, sin, velocity = np.asarray(observations, dtype=float).T
    return np.clip(-2.0 * np.arctan2(sin, cos) - 0.5 * velocity, -2, 2)[:, None]


class Idle:
    """A policy that never pushes."""

    def act(self, observations, envs):
        return np.zeros((len(observations), 1))


def make_pendulum():
    return gym.make("Pendulum-v1", max_episode_steps=30)


def test_a_negative_return_is_normalized_against_a_random_policy():
    result = evaluate_policy(Idle(), make_pendulum, episodes=6, seed=1, supervisor=swing_up)
    assert result.supervisor_return < 0 and result.normalization == "random"
    expected = (result.mean - result.random_return) / (
        result.supervisor_return - result.random_return
    )
    assert result.normalized == pytest.approx(expected)
    assert result.normalized != pytest.approx(result.mean / result.supervisor_return)
    same = evaluate_policy(
        dartil.supervisors.as_supervisor(swing_up), make_pendulum, 6, 1, supervisor=swing_up
    )
    assert same.normalized == pytest.approx(1.0)  # the supervisor itself: 1, exactly
    with pytest.warns(RuntimeWarning, match="undefined; it is NaN"):
        ratio = evaluate_policy(
            Idle(), make_pendulum, 6, 1, supervisor=swing_up, normalization="supervisor"
        )
    assert math.isnan(ratio.normalized)


def test_the_same_seed_gives_the_same_episodes_and_bad_arguments_are_named():
    first = evaluate_policy(Idle(), make_pendulum, episodes=3, seed=4)
    again = evaluate_policy(Idle(), make_pendulum, episodes=3, seed=4, backend="processes")
    np.testing.assert_array_equal(first.returns, again.returns)
    assert first.sem > 0 and math.isnan(first.normalized)
    with pytest.raises(ValueError, match="episodes"):
        evaluate_policy(Idle(), make_pendulum, episodes=0)
    with pytest.raises(ValueError, match="normalization must be one of"):
        evaluate_policy(Idle(), make_pendulum, normalization="max", supervisor=swing_up)


@pytest.mark.filterwarnings("ignore:the supervisor.s return")
def test_the_card_is_strict_json_and_names_the_training_time_limit(tmp_path):
    run = dartil.train(
        make_pendulum, swing_up, Ridge(), dartil.BehaviorCloning(),
        iterations=1, batch_size=1, eval_rollouts=2,
    )  # fmt: skip
    run.save(tmp_path / "policy")
    text = (tmp_path / "policy" / "card.json").read_text()

    def refuse(constant):
        raise ValueError(f"not strict JSON: {constant}")

    card = json.loads(text, parse_constant=refuse)
    assert card["last_record"]["estimated_loss"] is None  # (NaN in the record)
    assert card["env_source"]["env_kwargs"]["max_episode_steps"] == 30
    assert load_policy(tmp_path / "policy").card["last_record"]["estimated_loss"] is None


def test_evaluate_from_the_cli_uses_the_training_env_and_trains_rules(tmp_path):
    (tmp_path / "swing.py").write_text(
        "import numpy as np\n"
        "def act(observations, envs):\n"
        "    cos, sin, velocity = np.asarray(observations, dtype=float).T\n"
        "    return np.clip(-2.0 * np.arctan2(sin, cos) - 0.5 * velocity, -2, 2)[:, None]\n"
    )
    trained = run_cli(
        [
            DARTIL, "train", "--env", "Pendulum-v1", "--env-arg", "max_episode_steps=30",
            "--supervisor", "swing:act", "--method", "bc", "--learner", "ridge",
            "--iterations", "1", "--batch-size", "1", "--eval-rollouts", "2",
            "--save-learner", "pend",
        ],
        cwd=tmp_path,
        timeout=300,
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    evaluated = run_cli(
        [DARTIL, "evaluate", "pend", "--episodes", "4", "--supervisor", "swing:act"],
        cwd=tmp_path,
        timeout=300,
    )
    assert evaluated.returncode == 0, evaluated.stderr
    out = " ".join(evaluated.stdout.split())
    assert "(R - R_random) / (R_sup - R_random)" in out
    # The training env's 30-step episodes: the return is the one evaluate_policy gives there.
    policy = load_policy(tmp_path / "pend")
    result = evaluate_policy(policy, make_pendulum, episodes=4, seed=0, supervisor=swing_up)
    assert f"return {result.mean:.2f}" in out
    assert f"normalised {result.normalized:.3f}" in out
    lone = run_cli([DARTIL, "evaluate", "pend", "--normalization", "random"], cwd=tmp_path)
    assert lone.returncode == 2 and "apply with --supervisor" in lone.stderr


def test_evaluate_renders_at_most_max_frames(tmp_path):
    from PIL import Image

    trained = run_cli(
        [DARTIL, "train", "--iterations", "1", "--batch-size", "2", "--eval-rollouts", "2",
         "--save-learner", "grid"],
        cwd=tmp_path,
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    filmed = run_cli(
        [DARTIL, "evaluate", "grid", "--episodes", "1", "--render", "g.gif", "--max-frames", "9"],
        cwd=tmp_path,
    )
    assert filmed.returncode == 0, filmed.stderr
    with Image.open(tmp_path / "g.gif") as gif:
        assert 1 < gif.n_frames <= 9
    every = run_cli(
        [DARTIL, "evaluate", "grid", "--episodes", "1", "--render", "all.gif"], cwd=tmp_path
    )
    assert every.returncode == 0, every.stderr
    with Image.open(tmp_path / "all.gif") as gif:
        assert gif.n_frames > 9  # (the whole episode: 70 steps unless it ends sooner)


def test_the_kept_frames_by_hand():
    from dartil.rollout import kept_frames as _kept_frames

    frames = list(range(100))  # rendered at 50 frames a second: 2 s
    assert _kept_frames(frames, 50, None, None) == (frames, 0.02)
    kept, seconds = _kept_frames(frames, 50, 10, None)
    assert kept == list(range(0, 100, 5)) and seconds == pytest.approx(0.1)
    kept, seconds = _kept_frames(frames, 50, None, 7)  # every 15th: 7 frames of 0.3 s
    assert kept == list(range(0, 100, 15)) and seconds == pytest.approx(0.3)


class Pushed(gym.Env):
    """Reward a_0 (the first action component, in [-1, 1]) every step, T = 20."""

    horizon = 20

    def __init__(self) -> None:
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        assert self.action_space.contains(np.asarray(action, dtype=np.float32))
        self.t += 1
        return np.zeros(1, np.float32), float(action[0]), False, self.t >= 20, {}


class Saturated:
    """A supervisor whose raw action (5, 0) is far beyond the bounds; it clips itself
    unless unclipped, as an expert does."""

    def __init__(self, clip: bool = True) -> None:
        self.clip = clip

    def act(self, observations, envs):
        raw = np.tile([5.0, 0.0], (len(observations), 1))
        return np.clip(raw, -1.0, 1.0) if self.clip else raw

    def unclipped(self):
        return Saturated(clip=False)


def test_the_supervisor_under_noise_by_hand_in_both_conventions():
    """Noise N(0, 0.01 I) on a supervisor saturated at a_0 = 5 (raw) or 1 (clipped).
    The authors' convention clamps 5 + z to 1 always: the noise-free return exactly. The
    clipped one executes min(1, 1 + z): E = 1 - sd / sqrt(2 pi) = 0.96011 per step, with a
    per-step sd of sqrt(sd^2 / 2 - (sd / sqrt(2 pi))^2) = 0.0584, so over 50 x 20 steps
    the mean is within 4 s.e. = 0.0074 of it."""
    from dartil.evaluation import supervisor_under_noise

    raw = supervisor_under_noise(Saturated(), Pushed, 0.01, episodes=50, raw_actions=True)
    assert raw.supervisor_return == 20.0 and np.all(raw.returns == 20.0) and raw.normalized == 1
    clipped = supervisor_under_noise(Saturated(), Pushed, 0.01, episodes=50)
    assert clipped.supervisor_return == 20.0
    sd = 0.1
    expected = 1 - sd / math.sqrt(2 * math.pi)
    step_sd = math.sqrt(sd**2 / 2 - (sd / math.sqrt(2 * math.pi)) ** 2)
    assert abs(clipped.normalized - expected) < 4 * step_sd / math.sqrt(50 * 20)
    again = supervisor_under_noise(Saturated(), Pushed, 0.01, episodes=50)
    np.testing.assert_array_equal(again.returns, clipped.returns)  # same seed, same noise
    with pytest.raises(ValueError, match="continuous action space"):
        supervisor_under_noise(lambda o, e: np.zeros(len(o), int), _discrete, 0.01)
    with pytest.raises(ValueError, match="episodes"):
        supervisor_under_noise(Saturated(), Pushed, 0.01, episodes=0)


def _discrete():
    return gym.make("CartPole-v1", max_episode_steps=5)
