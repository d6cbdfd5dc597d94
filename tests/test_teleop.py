"""Keyboard teleoperation with noise injection, headless (issue 18)."""

import json
import os

import numpy as np
import pytest
from tests.forked_cli import DARTIL, run_cli

import dartil

pytest.importorskip("pygame")


def test_driving_key_map():
    from dartil.teleop import KEY_MAPS

    command = KEY_MAPS["driving"].command
    degrees = (-30, -15, 0, 15, 30)
    assert degrees[command(frozenset())] == 0
    assert degrees[command(frozenset({"left"}))] == degrees[command(frozenset({"up"}))] == 15
    assert degrees[command(frozenset({"right", "left shift"}))] == -30
    assert degrees[command(frozenset({"left", "right"}))] == 0
    lunar = KEY_MAPS["lunar"].command
    np.testing.assert_array_equal(lunar(frozenset({"up", "left"})), [1.0, -1.0])
    np.testing.assert_array_equal(lunar(frozenset()), [-1.0, 0.0])


def test_teleop_end_to_end_with_scripted_keys_and_a_closed_window(tmp_path):
    """Scripted key events through pygame's queue (SDL's dummy video driver): the labels
    are the keys' commands, eps-greedy noise changes what executes, and the data is on
    disk after the window closes mid-episode."""
    pytest.importorskip("torch")
    from dartil.teleop import KEY_MAPS

    script = [["up"]] * 25 + [[]] * 15 + [["down", "left shift"]] * 25 + [["right"]] * 55
    (tmp_path / "keys.json").write_text(json.dumps(script))
    out = tmp_path / "demos.data"
    result = run_cli(
        [DARTIL, "teleop", "driving", "--env-arg", "image_size=24",
         "--env-arg", "pixels_per_meter=1.0", "--episodes", "100", "--epsilon", "0.5",
         "--script", str(tmp_path / "keys.json"), "--out", str(out),
         "--learner-arg", "epochs=1"],
        timeout=300, cwd=tmp_path,
        env={**os.environ, "SDL_VIDEODRIVER": "dummy"},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "(the window was closed)" in " ".join(result.stdout.split())
    data = dartil.Dataset.load(out)
    # One step per scripted entry, then the step on which the window closed, with the
    # keys still held then ("right": -15 degrees, index 1).
    assert len(data) == len(script) + 1
    commands = [KEY_MAPS["driving"].command(frozenset(keys)) for keys in script]
    commands.append(commands[-1])
    assert commands[-1] == 1
    order = np.concatenate(data.episode_rows())
    np.testing.assert_array_equal(data.labels[order], commands)
    deviated = data.actions != data.labels
    assert 0.3 < deviated.mean() < 0.7  # eps = 0.5 over 121 steps
    last = data.episode_rows()[-1][-1]
    assert data.truncated[last]  # ended by the close (if not by a crash at that step too)
    assert data.n_episodes >= 2 and np.all(data.episode_epsilon == 0.5)


def test_keyboard_refuses_a_batch():
    from dartil.teleop import KeyboardSupervisor

    with pytest.raises(ValueError, match="one episode at a time"):
        KeyboardSupervisor(script=[]).act(np.zeros((2, 3)), [None, None])
    with pytest.raises(ValueError, match="key_map must be one of"):
        KeyboardSupervisor("piano")


def test_a_second_session_appends_and_never_overwrites(tmp_path):
    """An existing --out is refused (it holds a person's demonstrations); with --append the
    new episodes follow the earlier ones, with their own seeds. The wrong noise flag for
    the action space is refused, not ignored."""
    pytest.importorskip("torch")
    (tmp_path / "keys.json").write_text(json.dumps([["up"]] * 10))
    task = [
        DARTIL, "teleop", "driving", "--env-arg", "image_size=24", "--env-arg",
        "pixels_per_meter=1.0", "--script", "keys.json", "--out", "demos.data",
        "--learner-arg", "epochs=1", "--no-rollout", "--fps", "0",
    ]  # fmt: skip

    def session(*flags):
        return run_cli(
            [*task, *flags], timeout=300, cwd=tmp_path,
            env={**os.environ, "SDL_VIDEODRIVER": "dummy"},
        )  # fmt: skip

    first = session("--episodes", "1")
    assert first.returncode == 0, first.stderr
    before = dartil.Dataset.load(tmp_path / "demos.data")
    refused = session("--episodes", "1")
    assert refused.returncode == 2
    assert "'demos.data' exists (demonstrations of an earlier session?)" in refused.stderr
    assert len(dartil.Dataset.load(tmp_path / "demos.data")) == len(before)  # untouched
    wrong = session("--episodes", "1", "--append", "--covariance", "0.1")
    assert wrong.returncode == 2 and "--covariance does not apply" in wrong.stderr
    bytes_before = (tmp_path / "demos.data").read_bytes()
    other = run_cli(
        [*task[:4], "image_size=32", *task[5:], "--episodes", "1", "--append"],
        timeout=300, cwd=tmp_path,
        env={**os.environ, "SDL_VIDEODRIVER": "dummy"},
    )  # fmt: skip
    assert other.returncode == 2
    assert "holds demonstrations of another env or setting" in other.stderr
    assert (tmp_path / "demos.data").read_bytes() == bytes_before  # not a byte changed
    second = session("--episodes", "1", "--append")
    assert second.returncode == 0, second.stderr
    after = dartil.Dataset.load(tmp_path / "demos.data")
    assert after.n_episodes == before.n_episodes + 1
    assert list(after.episode_index) == list(range(after.n_episodes))
    assert len(set(after.episode_seed)) == after.n_episodes  # a new start, not a repeat
    first_rows = after.episode_rows()[0]
    np.testing.assert_array_equal(after.labels[first_rows], before.labels[before.episode_rows()[0]])


def test_a_script_with_an_unknown_key_is_refused_by_step():
    from dartil.teleop import KeyboardSupervisor

    with pytest.raises(ValueError, match="script step 1: unknown key name 'upp'"):
        KeyboardSupervisor("lunar", script=[["up"], ["upp"]])


def test_a_takeover_session_keeps_only_the_persons_segments(tmp_path):
    """HG-DAgger with a person (issue 47): the learner drives, Space held takes over; only
    the held steps join the data, labelled with the keys' commands, as the next
    iteration; the takeovers are counted."""
    pytest.importorskip("torch")
    from dartil.rollout import Actor
    from dartil.teleop import KEY_MAPS

    task = [
        DARTIL, "teleop", "driving", "--env-arg", "image_size=24", "--env-arg",
        "pixels_per_meter=1.0", "--out", "demos.data", "--learner-arg", "epochs=1",
        "--no-rollout", "--fps", "0", "--epsilon", "0",
    ]  # fmt: skip

    def session(script, *flags):
        (tmp_path / "keys.json").write_text(json.dumps(script))
        return run_cli(
            [*task, "--script", "keys.json", *flags], timeout=300, cwd=tmp_path,
            env={**os.environ, "SDL_VIDEODRIVER": "dummy"},
        )  # fmt: skip

    missing = session([[]], "--takeover")
    assert missing.returncode != 0 and "needs demonstrations to fit the learner" in missing.stderr
    first = session([["up"]] * 10, "--episodes", "1")
    assert first.returncode == 0, first.stderr
    before = dartil.Dataset.load(tmp_path / "demos.data")
    # 30 steps: the learner drives 5, the person holds Space (and Left) 5, lets go 10,
    # takes over again 4 (Right), lets go; the script's end closes the window.
    script = [[]] * 5 + [["space", "left"]] * 5 + [[]] * 10 + [["space", "right"]] * 4 + [[]] * 6
    took = session(script, "--takeover", "--episodes", "3")
    assert took.returncode == 0, took.stderr
    after = dartil.Dataset.load(tmp_path / "demos.data")
    assert after.episode_rows()[0].tolist() == before.episode_rows()[0].tolist()
    assert (after.actors == Actor.SUPERVISOR).all()
    # The script runs on across the session's episodes (the learner may crash early):
    # step t of a new episode is script step offset + t. The new rows are exactly the
    # steps where Space was held, labelled with the other keys' command.
    command = KEY_MAPS["driving"].command
    new_episodes = np.flatnonzero(after.episode_iteration == 1)
    offset, kept, takeovers = 0, [], 0
    for e in new_episodes:
        rows = after.episode_rows()[e]
        steps = after.steps[rows] + offset
        kept += [(int(t), int(label)) for t, label in zip(steps, after.labels[rows], strict=True)]
        held = [("space" in script[t]) if t < len(script) else False
                for t in range(offset, offset + int(after.episode_length[e]))]  # fmt: skip
        takeovers += sum(1 for i, h in enumerate(held) if h and (i == 0 or not held[i - 1]))
        offset += int(after.episode_length[e])
    expected = [
        (t, command(frozenset(script[t]) - {"space"}))
        for t in range(min(offset, len(script)))
        if "space" in script[t]
    ]
    assert kept == expected and len(kept) > 0
    assert f"{takeovers} takeovers this session" in " ".join(took.stdout.split())
