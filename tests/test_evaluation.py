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


def test_a_negative_return_is_normalised_against_a_random_policy():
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
