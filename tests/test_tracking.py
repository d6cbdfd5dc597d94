"""Runs people can watch: the per-iteration callback and the trackers (issue 17)."""

import contextlib
import csv
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
from sklearn.svm import LinearSVC
from tests.forked_cli import DARTIL, run_cli

import dartil
from dartil.tracking import SCALARS, CSVTracker, IterationTimes, TrackingConfig, scalars


def _train(make_grid, grid_supervisor, **kwargs):
    options = {"iterations": 2, "batch_size": 2, "eval_rollouts": 2} | kwargs
    return dartil.train(
        make_grid, grid_supervisor, LinearSVC(), dartil.DART(0.5, estimation_rollouts=3), **options
    )


def _event_scalars(directory: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (events,) = directory.rglob("events.out.tfevents.*")
    accumulator = EventAccumulator(str(events.parent))
    accumulator.Reload()
    return {
        tag: [(e.step, e.value) for e in accumulator.Scalars(tag)]
        for tag in accumulator.Tags()["scalars"]
    }


def test_callbacks_see_every_record_and_its_times(make_grid, grid_supervisor):
    seen = []
    run = _train(make_grid, grid_supervisor, callbacks=[lambda r, t: seen.append((r, t))])
    assert [record for record, _ in seen] == run.history
    for _, times in seen:
        assert isinstance(times, IterationTimes)
        assert min(times.collect, times.fit, times.evaluate) >= 0
        assert times.collect + times.fit + times.evaluate <= times.total + 1e-6
    assert _train(make_grid, grid_supervisor).history == run.history  # watching changes nothing
    with pytest.raises(TypeError, match="callbacks must be callables"):
        _train(make_grid, grid_supervisor, callbacks=[42])


def test_scalars_hold_what_the_issue_lists(make_grid, grid_supervisor):
    record = _train(make_grid, grid_supervisor).history[1]
    values = scalars(record, IterationTimes(1.0, 2.0, 3.0, 6.5, estimate=0.5))
    for name in ("reward", "normalized_reward", "surrogate_loss", "surrogate_loss_rate"):
        assert values[name] == getattr(record, name)
    for name in ("epsilon", "beta", "samples", "demonstrations", "noise_trace"):
        assert values[name] == getattr(record, name)
    assert values["collect_seconds"] == 1.0 and values["fit_seconds"] == 2.0
    assert "success_rate" not in values  # NaN: the Grid World defines no success
    assert values["compute_seconds"] == 3.5  # (6.5 less the evaluation's 3)
    assert math.isnan(IterationTimes(1.0, 2.0, 3.0, 6.5).compute)  # (an older checkpoint's)
    assert "label_seconds" not in values  # (NaN: not measured)


class Slow:
    """A supervisor that takes at least 3 ms a call (what a planner's labels cost)."""

    def __init__(self, supervisor) -> None:
        self.supervisor, self.calls = supervisor, 0

    def act(self, observations, envs):
        self.calls += 1
        time.sleep(0.003)
        return self.supervisor.act(observations, envs)


def test_the_seconds_split_into_labelling_fitting_estimation_and_evaluation(
    make_grid, grid_supervisor
):
    """Each part is its own interval inside the iteration, so the parts add up to at most
    the total; the labelling is inside the collection, at least its calls' sleeps; only
    DART estimates; the compute is the total less the evaluation (issue 46)."""
    slow = Slow(grid_supervisor)
    seen = []

    def run(method):
        seen.clear()
        dartil.train(
            make_grid, slow, LinearSVC(), method, iterations=2, batch_size=2, eval_rollouts=2,
            callbacks=[lambda r, t: seen.append(t)],
        )  # fmt: skip
        return list(seen)

    for times in run(dartil.DART(0.5, estimation_rollouts=3)):
        parts = (times.collect, times.fit, times.estimate, times.evaluate)
        assert min(parts) >= 0 and sum(parts) <= times.total + 1e-6
        assert times.compute == times.total - times.evaluate
        assert 0 < times.label <= times.collect
    labelling = [t.label for t in seen]
    assert all(t.estimate > 0 for t in seen[1:2])  # (C = 3 rollouts after n = 1's fit)
    # The supervisor labels every step it visits, training steps included: each of
    # iteration 0's calls slept 3 ms, and there was at least one a step of the longest
    # of its 2 demonstrations.
    assert labelling[0] >= 0.003
    bc = run(dartil.BehaviorCloning())
    assert [t.estimate for t in bc] == [0.0] * 3  # (no estimate is made: none is timed)


def test_tensorboard_and_csv_trackers_write_every_iteration(tmp_path, make_grid, grid_supervisor):
    pytest.importorskip("tensorboard")
    from dartil.tracking import TensorBoardTracker

    with TensorBoardTracker(tmp_path / "tb") as board, CSVTracker(tmp_path / "log.csv") as table:
        run = _train(make_grid, grid_supervisor, callbacks=[board, table])
    found = _event_scalars(tmp_path / "tb")
    unset = ("success_rate", "failure_steps", "supervisor_loss_rate")  # (NaN here: not logged)
    expected = {f"dartil/{name}" for name in SCALARS if name not in unset}
    expected |= {"dartil/collect_seconds", "dartil/fit_seconds"}
    assert expected <= set(found)
    for name in ("reward", "surrogate_loss_rate", "epsilon", "samples"):
        steps, values = zip(*found[f"dartil/{name}"], strict=True)
        assert steps == (0, 1, 2)
        want = [getattr(r, name) for r in run.history]
        np.testing.assert_allclose(values, want, rtol=1e-6)  # stored as float32
    with open(tmp_path / "log.csv") as handle:
        rows = list(csv.DictReader(handle))
    earlier = tmp_path / "earlier.csv"
    earlier.write_text("kept\n")
    with CSVTracker(earlier):  # nothing logged: the earlier file stays
        pass
    assert earlier.read_text() == "kept\n"
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2]
    assert [float(r["reward"]) for r in rows] == [r.reward for r in run.history]
    assert [r["samples"] for r in rows] == [str(r.samples) for r in run.history]  # "70"


@pytest.mark.slow
def test_wandb_tracker_writes_an_offline_run(tmp_path, make_grid, grid_supervisor):
    pytest.importorskip("wandb")
    config = TrackingConfig(wandb=True, wandb_dir=str(tmp_path))
    (tracker,) = config.open("grid/dart", {"seed": 0})
    with tracker:
        _train(make_grid, grid_supervisor, callbacks=[tracker])
    (log,) = tmp_path.rglob("offline-run-*/run-*.wandb")
    # W&B's own service process writes the file; under load its last records can land a
    # moment after finish() returns.
    deadline, content = time.monotonic() + 20, b""
    while time.monotonic() < deadline:
        content = log.read_bytes()
        if b"surrogate_loss_rate" in content and b"collect_seconds" in content:
            break
        time.sleep(0.2)
    assert b"surrogate_loss_rate" in content and b"collect_seconds" in content


@pytest.mark.slow
def test_cli_train_with_wandb_writes_an_offline_run_with_its_config(tmp_path, monkeypatch):
    """Started by a process that runs W&B itself (as a notebook or this test session
    does), the command hands its run to that process's W&B service (WANDB_SERVICE is
    inherited), which resolves paths from its own directory: the run's file must still
    land in --wandb-dir. (With a relative directory it was never written.)"""
    wandb = pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_SILENT", "true")
    parent = wandb.init(mode="offline", dir=str(tmp_path / "parent"), project="parent")
    parent.finish()
    assert "WANDB_SERVICE" in os.environ  # (the service the command will join)
    tiny = ["--iterations", "1", "--batch-size", "2", "--eval-rollouts", "2"]
    result = run_cli(
        [DARTIL, "train", *tiny, "--method", "dagger", "--wandb", "--wandb-dir", "runs"],
        timeout=300,
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr
    (log,) = (tmp_path / "runs").rglob("offline-run-*/run-*.wandb")
    deadline, content = time.monotonic() + 20, b""
    while time.monotonic() < deadline:  # (W&B's service may write its last records late)
        content = log.read_bytes()
        if b"surrogate_loss_rate" in content:
            break
        time.sleep(0.2)
    assert b"surrogate_loss_rate" in content
    for value in (b"DAgger", b"linear-svc", b"batch_size"):  # the run's config
        assert value in content, value


def test_cli_train_tracks_saves_and_restarts_from_its_data(tmp_path):
    pytest.importorskip("tensorboard")
    tiny = ["--iterations", "1", "--batch-size", "2", "--eval-rollouts", "2"]
    data = tmp_path / "grid.data"
    result = run_cli(
        [DARTIL, "train", *tiny, "--tensorboard", str(tmp_path / "tb"), "--save-data", str(data)],
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert f"dataset (210 steps) written to {data}" in result.stdout.replace("\n", "")
    assert "dartil/reward" in _event_scalars(tmp_path / "tb")
    again = run_cli(
        [DARTIL, "train", *tiny, "--initial-data", str(data), "--method", "dagger"],
        timeout=300,
    )
    assert again.returncode == 0, again.stderr
    assert dartil.Dataset.load(data).n_episodes == 3
    broken = tmp_path / "broken.data"
    broken.write_bytes(data.read_bytes()[:100])
    bad = run_cli([DARTIL, "train", *tiny, "--initial-data", str(broken)])
    assert bad.returncode == 2 and "broken.data is not a complete dartil dataset" in bad.stderr


def test_figure_runs_track_each_cell(tmp_path):
    pytest.importorskip("tensorboard")
    from tests.test_experiments import tiny_spec

    from dartil.experiments.runner import run_figure

    spec = tiny_spec(environments=1)
    tracking = TrackingConfig(tensorboard=str(tmp_path / "tb"))
    frame = run_figure(spec, tmp_path / "runs", tracking=tracking)
    cells = sorted(p.name for p in (tmp_path / "tb" / spec.run_name).iterdir())
    assert len(cells) == frame.groupby(["panel", "method"]).ngroups
    assert cells[0].startswith("p0-m00-e000")


def test_line_tracker_prints_a_line_per_iteration(capsys):
    import math
    from types import SimpleNamespace

    from dartil.tracking import LineTracker

    record = SimpleNamespace(**{**{name: 0.5 for name in SCALARS}, "reward": 12.25}, iteration=3)
    tracker = LineTracker("fig4/p0-m01-e002")
    tracker(record, IterationTimes(1.0, 2.0, 3.0, 90.0))
    tracker(record, IterationTimes(*[math.nan] * 4))
    tracker(record, IterationTimes(1.0, 2.0, 3.0, 90.0, replayed=True))  # the earlier run's
    lines = capsys.readouterr().out.splitlines()
    assert lines == [
        "fig4/p0-m01-e002: iteration 3 done, reward 12.25 (1.5 min)",
        "fig4/p0-m01-e002: iteration 3 done, reward 12.25 (read back)",
        "fig4/p0-m01-e002: iteration 3 done, reward 12.25 (read back)",
    ]
    assert TrackingConfig(lines=True).enabled and not TrackingConfig().enabled
    assert isinstance(TrackingConfig(lines=True).open("x")[0], LineTracker)


class _Stop(Exception):
    pass


def test_a_resumed_run_holds_each_step_once_in_tensorboard(tmp_path, make_grid, grid_supervisor):
    """A resumed run replays its earlier iterations, with the times they took, to a new
    event file in the same run directory; TensorBoard's readers then see each step once
    (the new file purges the earlier ones' steps), and a repeated run changes nothing."""
    pytest.importorskip("tensorboard")
    from dartil.tracking import TensorBoardTracker

    def stop_at_1(record, times):
        if record.iteration == 1:
            raise _Stop

    checkpoint, logdir = tmp_path / "checkpoint", tmp_path / "tb" / "run"
    with pytest.raises(_Stop), TensorBoardTracker(logdir) as board:
        _train(make_grid, grid_supervisor, checkpoint=checkpoint, callbacks=[board, stop_at_1])
    for _ in range(2):  # resumed, then repeated once it is finished
        time.sleep(1.1)  # (event files are named by the second they start in)
        with TensorBoardTracker(logdir) as board:
            run = _train(make_grid, grid_supervisor, checkpoint=checkpoint, callbacks=[board])
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        accumulator = EventAccumulator(str(logdir))
        accumulator.Reload()
        steps = [e.step for e in accumulator.Scalars("dartil/reward")]
        assert steps == [0, 1, 2]
        assert [e.value for e in accumulator.Scalars("dartil/reward")] == pytest.approx(
            [r.reward for r in run.history]
        )
        fit = accumulator.Scalars("dartil/fit_seconds")
        assert [e.step for e in fit] == [0, 1, 2] and all(e.value >= 0 for e in fit)
    assert len(list(logdir.glob("events.out.tfevents.*"))) == 3


def test_a_session_opens_its_trackers_at_the_first_iteration_and_closes_them_with_the_exit(
    tmp_path, monkeypatch
):
    """A run refused before its first iteration leaves no log; one that an error or a
    signal stops closes its trackers as stopped, with that exit code (W&B then lists it
    as failed, not finished)."""
    from types import SimpleNamespace

    from dartil.interrupts import Interrupted
    from dartil.tracking import Tracker

    ended = []

    class Recorder(Tracker):
        def log(self, step, values):
            pass

        def close(self):
            ended.append(0)

        def stopped(self, exit_code):
            ended.append(exit_code)

    monkeypatch.setattr(TrackingConfig, "open", lambda self, name, config=None: [Recorder()])
    config = TrackingConfig(lines=True)
    record = SimpleNamespace(**{name: 0.5 for name in SCALARS}, iteration=0)
    times = IterationTimes(1.0, 1.0, 1.0, 3.0)
    for stop, code in (
        (ValueError("refused"), None),
        (ValueError("failed"), 1),
        (Interrupted(15), 143),
        (None, 0),
    ):
        ended.clear()
        with contextlib.suppress(ValueError, Interrupted), config.session("run") as callbacks:
            if code is not None:
                callbacks[0](record, times)
            if stop is not None:
                raise stop
        assert ended == ([] if code is None else [code])
    ended.clear()
    with pytest.raises(ValueError), Recorder():
        raise ValueError
    assert ended == [1]


def test_csv_tracker_refuses_a_path_that_cannot_be_a_file(tmp_path):
    (tmp_path / "file").write_text("")
    for path, what in (
        (tmp_path, "a directory"),
        (tmp_path / "file" / "log.csv", "under the file"),
    ):
        with pytest.raises(ValueError, match=f"path must name a CSV file.*{what}"):
            CSVTracker(path)


def test_cli_runs_that_differ_are_separate_tensorboard_runs_and_a_refused_one_leaves_none(
    tmp_path,
):
    from tests.test_cli import TINY, _dartil

    pytest.importorskip("tensorboard")
    board = tmp_path / "tb"
    for extra in (["--seed", "1"], ["--seed", "2"], ["--seed", "2", "--learner", "tree"]):
        result = _dartil("train", *TINY, *extra, "--tensorboard", str(board))
        assert result.returncode == 0, result.stderr
    refused = _dartil("train", *TINY, "--learner", "ridge", "--tensorboard", str(board))
    assert refused.returncode == 2, refused.stderr
    runs = sorted(p.parent.relative_to(board) for p in board.rglob("events.out.tfevents.*"))
    assert len(runs) == 3, runs
    assert [p.parts[:3] for p in runs] == [("train", "dartil-GridWorld-v0", "DART(eps0=0.5)")] * 3
    assert sorted(p.name.split("-")[1] for p in runs) == ["1", "2", "2"]


def test_a_csv_log_whose_first_rows_were_read_back_without_times_goes_on(tmp_path):
    """A run resumed from a checkpoint that kept no times: its CSV has every time column
    from the first row on, so the new iterations' times fit in."""
    from types import SimpleNamespace

    record = SimpleNamespace(**{name: 0.5 for name in SCALARS}, iteration=0)
    with CSVTracker(tmp_path / "log.csv") as table:
        table(record, IterationTimes(*[float("nan")] * 4, replayed=True))
        record.iteration = 1
        table(record, IterationTimes(1.0, 2.0, 3.0, 6.5))
    with open(tmp_path / "log.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [(r["iteration"], r["fit_seconds"]) for r in rows] == [("0", ""), ("1", "2.0")]


def test_a_run_ended_by_sys_exit_0_closes_its_trackers_as_finished():
    from dartil.tracking import _exit_code

    assert [_exit_code(e) for e in (SystemExit(), SystemExit(0), SystemExit(3))] == [0, 0, 3]
    assert [_exit_code(e) for e in (KeyboardInterrupt(), ValueError())] == [130, 1]


class _Watching(CSVTracker):
    """A tracker that keeps the videos it is shown, and the steps whose scalars it had
    logged by then."""

    def __init__(self, path):
        super().__init__(path)
        self.videos, self.logged = [], []

    def log(self, step, values):
        self.logged.append(step)
        super().log(step, values)

    def log_video(self, step, path, frames, fps):
        self.videos.append((step, Path(path).name, len(frames), fps, list(self.logged)))


def test_rollout_videos_every_k_iterations_reach_the_trackers(tmp_path, make_grid, grid_supervisor):
    """Iterations 0, 2 and N = 3 (k = 2) are filmed: one learner rollout each, an mp4 in
    the directory, handed to every tracker after that iteration's scalars; the run's
    records are the same as without."""
    pytest.importorskip("av")
    import functools

    from dartil.tracking import RolloutVideo
    from dartil.video import read_video

    make_rendered = functools.partial(make_grid, render_mode="rgb_array")
    with _Watching(tmp_path / "log.csv") as watching:
        video = RolloutVideo(make_rendered, 2, tmp_path / "videos", (watching,), iterations=3)
        filmed = _train(make_grid, grid_supervisor, callbacks=[watching, video], iterations=3)
    plain = _train(make_grid, grid_supervisor, iterations=3)
    assert filmed.history == plain.history
    assert [v[0] for v in watching.videos] == [0, 2, 3]
    for step, name, frames, fps, logged in watching.videos:
        assert name == f"iteration-{step:03d}.mp4" and step in logged
        assert len(read_video(tmp_path / "videos" / name)) == frames and fps > 0
    assert sorted(p.name for p in video.written) == [v[1] for v in watching.videos]
    with pytest.raises(ValueError, match="every"):
        RolloutVideo(make_rendered, 0, tmp_path)


def test_tensorboard_shows_the_rollout_as_an_animated_image(tmp_path, make_grid, grid_supervisor):
    pytest.importorskip("tensorboard")
    pytest.importorskip("av")
    import functools

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from dartil.tracking import RolloutVideo, TensorBoardTracker

    make_rendered = functools.partial(make_grid, render_mode="rgb_array")
    with TensorBoardTracker(tmp_path / "tb") as board:
        video = RolloutVideo(make_rendered, 1, tmp_path / "videos", (board,), max_frames=20)
        _train(make_grid, grid_supervisor, callbacks=[board, video])
    (events,) = (tmp_path / "tb").rglob("events.out.tfevents.*")
    accumulator = EventAccumulator(str(events.parent), size_guidance={"images": 0})
    accumulator.Reload()
    images = accumulator.Images("dartil/rollout")
    assert [image.step for image in images] == [0, 1, 2]
    assert images[0].encoded_image_string[:6] == b"GIF89a"


def test_cli_train_films_the_learner(tmp_path):
    pytest.importorskip("av")
    result = run_cli(
        [DARTIL, "train", "--env", "dartil/GridWorld-v0", "--iterations", "2", "--batch-size",
         "1", "--eval-rollouts", "1", "--video-every", "2", "--video-dir", tmp_path / "v"],
        cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in (tmp_path / "v").iterdir()) == [
        "iteration-000.mp4",
        "iteration-002.mp4",
    ]
    refused = run_cli([DARTIL, "train", "--video-dir", tmp_path / "w", "--iterations", "1"])
    assert refused.returncode != 0 and "--video-dir applies with --video-every" in refused.stderr


@pytest.mark.slow
def test_wandb_gets_the_rollout_videos_on_their_own_axis(tmp_path, make_grid, grid_supervisor):
    pytest.importorskip("wandb")
    pytest.importorskip("av")
    import functools

    from dartil.tracking import RolloutVideo

    config = TrackingConfig(wandb=True, wandb_dir=str(tmp_path))
    (tracker,) = config.open("grid/video", {"seed": 0})
    make_rendered = functools.partial(make_grid, render_mode="rgb_array")
    with tracker:
        video = RolloutVideo(make_rendered, 2, tmp_path / "videos", (tracker,), max_frames=20)
        _train(make_grid, grid_supervisor, callbacks=[tracker, video])
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and len(list(tmp_path.rglob("media/videos/**/*.mp4"))) < 2:
        time.sleep(0.2)
    assert len(list(tmp_path.rglob("media/videos/**/*.mp4"))) == 2  # iterations 0 and 2


@pytest.mark.slow
@pytest.mark.parametrize(
    ("env", "supervisor", "module"),
    [("Hopper-v5", "expert", "mujoco"), ("LunarLander-v3", "heuristic", "Box2D")],
)
def test_the_cli_films_mujoco_and_lunarlander_headless(tmp_path, env, supervisor, module):
    """Without a display (MuJoCo renders by EGL, which train sets as evaluate does) and
    with a regressor whose actions may pass a bound (clipped, as evaluate clips them)."""
    pytest.importorskip(module)
    pytest.importorskip("av")
    from dartil.video import read_video

    options = ["--env-arg", "continuous=True"] if module == "Box2D" else []
    environment = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    result = run_cli(
        [DARTIL, "train", "--env", env, *options, "--env-arg", "max_episode_steps=60",
         "--supervisor", supervisor, "--learner", "ridge", "--method", "bc", "--iterations",
         "1", "--batch-size", "1", "--eval-rollouts", "1", "--video-every", "1",
         "--video-dir", tmp_path / "v"],
        cwd=tmp_path, env=environment, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    for name in ("iteration-000.mp4", "iteration-001.mp4"):
        frames = read_video(tmp_path / "v" / name)
        assert 1 < len(frames) <= 61 and frames.std() > 0  # (a picture, not a blank)
