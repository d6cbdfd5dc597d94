"""Full transitions in the aggregate, its file, and the formats others read (issue 17)."""

import importlib
import json
import os
import pickle
import sys
import warnings
import zipfile
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from sklearn.linear_model import LogisticRegression
from sklearn.svm import LinearSVC

import dartil
from dartil.data import EPISODE_FIELDS, STEP_FIELDS, Dataset, FrameStore
from dartil.data.file import DatasetFileError


def _grid_run(make_grid, grid_supervisor, method=None, **kwargs):
    return dartil.train(
        make_grid,
        grid_supervisor,
        LinearSVC(),
        method or dartil.DART(0.5, estimation_rollouts=3),
        iterations=2,
        batch_size=3,
        eval_rollouts=3,
        **kwargs,
    )


@pytest.fixture(scope="module")
def grid_run(make_grid, grid_supervisor):
    return _grid_run(make_grid, grid_supervisor)


def _assert_same(a, b):
    for name in STEP_FIELDS:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    for name in EPISODE_FIELDS:
        x, y = np.asarray(getattr(a, "episode_" + name)), np.asarray(getattr(b, "episode_" + name))
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert a.infos.keys() == b.infos.keys()
    for key in a.infos:
        np.testing.assert_array_equal(a.infos[key], b.infos[key])


def test_each_episode_replays_exactly_from_its_seed_and_actions(grid_run, make_grid):
    """The stored transitions are the env's: reset with the episode's seed and step its
    executed actions, and the observations (T + 1 of them), rewards, flags and infos
    come back."""
    data = grid_run.data
    assert data.n_episodes == 1 + 3 + 3 and set(data.infos) == {"slipped", "state"}
    for k, rows in enumerate(data.episode_rows()):
        env = make_grid()
        obs, _ = env.reset(seed=int(data.episode_seed[k]))
        np.testing.assert_array_equal(obs, data.observations[rows[0]])
        for i, row in enumerate(rows):
            obs, reward, terminated, _, info = env.step(int(data.actions[row]))
            assert reward == data.rewards[row] and terminated == data.terminated[row]
            assert info["state"] == data.infos["state"][row]
            after = data.observations[rows[i + 1]] if i + 1 < len(rows) else None
            np.testing.assert_array_equal(
                obs, after if after is not None else data.episode_final_observations[k]
            )
        # The Grid World never ends itself: T = 70 ends every episode, as truncation.
        assert len(rows) == data.episode_length[k] == 70
        assert data.truncated[rows].tolist() == [False] * 69 + [True]
        assert data.episode_return[k] == pytest.approx(data.rewards[rows].sum())
    assert data.episode_iteration.tolist() == [0, 1, 1, 1, 2, 2, 2]
    assert data.episode_beta.tolist() == [1.0] * 7
    assert data.episode_epsilon[0] == 0.5  # DART's eps_0 at every iteration before the update
    assert np.all(data.labels[data.actors == 0] >= 0)


def test_save_and_load_are_lossless_in_memory_and_in_place(tmp_path, grid_run):
    path = grid_run.data.save(tmp_path / "grid.data")  # the path given, no suffix added
    assert path == tmp_path / "grid.data" and path.is_file()
    assert not list(tmp_path.glob(".*tmp"))
    for mode in ("memory", "disk", "auto"):
        back = dartil.Dataset.load(path, observations=mode)
        _assert_same(grid_run.data, back)
        assert isinstance(back.observations, FrameStore) == (mode == "disk")
    again = dartil.Dataset.load(path, observations="disk").save(tmp_path / "again.data")
    _assert_same(grid_run.data, dartil.Dataset.load(again))  # frames copied from the file
    with zipfile.ZipFile(path) as archive:
        index = json.loads(archive.read("dartil-dataset.json"))
    assert index["format"] == "dartil.Dataset" and index["version"] == 2
    assert index["steps"] == len(grid_run.data) == 7 * 70


def test_a_damaged_or_foreign_file_is_refused_by_name(tmp_path, grid_run):
    path = grid_run.data.save(tmp_path / "grid.data")
    whole = path.read_bytes()
    cut = tmp_path / "cut.data"
    cut.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(DatasetFileError, match=r"cut.data is not a complete dartil dataset"):
        dartil.Dataset.load(cut)
    flipped = bytearray(whole)
    flipped[len(whole) // 3] ^= 0xFF  # inside a member: its CRC no longer matches
    bad = tmp_path / "flipped.data"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(DatasetFileError, match=r"flipped\.data"):
        dartil.Dataset.load(bad, observations="memory")
    old = tmp_path / "old.npz"
    np.savez(old, observations=np.zeros(3), labels=np.zeros(3))  # dartil 0.1's layout
    with pytest.raises(DatasetFileError, match=r"no dartil-dataset.json.*dartil 0.1"):
        dartil.Dataset.load(old)
    for name, index, message in (
        ("newer", lambda index: {**index, "version": 3}, "version 3; this dartil reads"),
        ("list", lambda index: list(index), r"list.data's dartil-dataset.json is not a dartil"),
    ):
        other = tmp_path / f"{name}.data"
        with zipfile.ZipFile(path) as source, zipfile.ZipFile(other, "w") as target:
            for member in source.namelist():
                data = source.read(member)
                if member == "dartil-dataset.json":
                    data = json.dumps(index(json.loads(data))).encode()
                target.writestr(member, data)
        with pytest.raises(DatasetFileError, match=message):
            dartil.Dataset.load(other)
    with pytest.raises(IsADirectoryError, match="is a directory"):
        grid_run.data.save(tmp_path)
    with pytest.raises(ValueError, match="observations must be 'auto', 'memory' or 'disk'"):
        dartil.Dataset.load(path, observations="mmap")


def test_a_failed_save_leaves_the_old_file(tmp_path, grid_run, monkeypatch):
    path = grid_run.data.save(tmp_path / "grid.data")
    before = path.read_bytes()
    import dartil.data.file as dataset_file

    def broken(handle, values):
        raise KeyboardInterrupt

    monkeypatch.setattr(dataset_file, "_write_array", broken)
    with pytest.raises(KeyboardInterrupt):
        grid_run.data.save(path)
    assert path.read_bytes() == before and sorted(tmp_path.iterdir()) == [path]


def test_driving_frames_on_disk_round_trip_without_loading(tmp_path):
    pytest.importorskip("torch")
    from dartil.envs.driving import PlannerSupervisor
    from dartil.learners import CNNClassifier

    make = partial(gym.make, "dartil/Driving-v0", image_size=24, pixels_per_meter=1.0)
    run = dartil.train(
        make,
        PlannerSupervisor(depth=2, hold=4),
        CNNClassifier(epochs=1),
        dartil.FixedNoise(0.3),
        iterations=1,
        batch_size=2,
        eval_rollouts=1,
        data_dir=tmp_path / "frames",
    )
    data = run.data
    assert isinstance(data.observations, FrameStore)
    assert isinstance(data.episode_final_observations, FrameStore)
    assert data.episode_final_observations.shape == (3, 24, 24)
    assert {"distance", "crashed"} <= set(data.infos)
    path = data.save(tmp_path / "driving.data")
    back = dartil.Dataset.load(path, observations="disk")
    assert back.observations.dtype == np.uint8
    _assert_same(data, back)
    # A crash terminates; otherwise T (or the env's own limit) truncates.
    for rows in data.episode_rows():
        last = rows[-1]
        assert data.terminated[last] or data.truncated[last]
        assert not (data.terminated[rows[:-1]] | data.truncated[rows[:-1]]).any()
        assert data.terminated[last] == bool(data.infos["crashed"][last])


def test_lunar_continuous_transitions_round_trip(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("Box2D")
    from dartil.envs.lunar import HeuristicSupervisor, make_lunar
    from dartil.learners import TorchMLPRegressor

    run = dartil.train(
        make_lunar,
        HeuristicSupervisor(),
        TorchMLPRegressor(epochs=1),
        dartil.DART(estimation_rollouts=2),
        iterations=2,
        batch_size=2,
        eval_rollouts=1,
    )
    data = run.data
    assert data.labels.dtype == np.float32 and data.labels.shape[1] == 2
    traces = [run.history[n].noise_trace for n in data.episode_iteration]
    np.testing.assert_array_equal(data.episode_noise_trace, traces)  # each episode's Sigma
    assert traces[-1] > 0 and data.episode_epsilon[-1] == 0
    _assert_same(data, dartil.Dataset.load(data.save(tmp_path / "lunar.data")))


def test_minari_export_reads_back_and_trains(tmp_path, monkeypatch, grid_run, make_grid):
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    data = grid_run.data
    data.to_minari("dartil/grid-dart-v0", env=make_grid().spec)
    episodes = list(minari.load_dataset("dartil/grid-dart-v0").iterate_episodes())
    assert len(episodes) == data.n_episodes
    for k, (episode, rows) in enumerate(zip(episodes, data.episode_rows(), strict=True)):
        assert len(episode.actions) == len(rows) and len(episode.observations) == len(rows) + 1
        np.testing.assert_array_equal(episode.actions, data.actions[rows])
        np.testing.assert_array_equal(episode.infos["label"][:-1], data.labels[rows])
        np.testing.assert_array_equal(episode.infos["actor"][:-1], data.actors[rows])
        np.testing.assert_array_equal(episode.observations[-1], data.episode_final_observations[k])
        np.testing.assert_array_equal(episode.rewards, data.rewards[rows])
        assert episode.infos["epsilon"][0] == data.episode_epsilon[k]
    back = dartil.Dataset.from_minari("dartil/grid-dart-v0")
    # The round trip gives the dataset back as it was: its rows in their order (time-major
    # lockstep batches), its episodes' keys and lengths, its steps' t.
    steps = ("observations", "labels", "actions", "actors", "rewards", "truncated")
    for name in (*steps, "iterations", "episodes", "steps"):
        np.testing.assert_array_equal(getattr(back, name), getattr(data, name))
    np.testing.assert_array_equal(back.infos["state"], data.infos["state"])
    np.testing.assert_array_equal(back.episode_index, data.episode_index)
    np.testing.assert_array_equal(back.episode_length, data.episode_length)
    assert list(data.episode_index) != list(range(data.n_episodes))  # (per iteration)
    np.testing.assert_array_equal(back.episode_iteration, data.episode_iteration)
    np.testing.assert_array_equal(back.episode_seed, data.episode_seed)  # the reset seeds
    # The env the data came from survives the round trip (Minari keeps its spec).
    assert data.source is not None and back.source == data.source
    # Someone else's demonstrations start a DAgger run, in place of iteration 0's.
    run = dartil.train(
        make_grid,
        dartil.TabularSupervisor.from_env(make_grid()),
        LinearSVC(),
        dartil.DAgger(),
        iterations=1,
        batch_size=2,
        eval_rollouts=2,
        initial_data=back,
        initial_demonstrations=0,
    )
    assert [r.demonstrations for r in run.history] == [7, 9]
    assert run.history[0].samples == len(back)
    assert run.data.episode_iteration.tolist() == [-1] * 7 + [1, 1]


def test_initial_data_is_checked(make_grid, grid_supervisor, grid_run):
    with pytest.raises(ValueError, match="initial_demonstrations must be a positive integer"):
        _grid_run(make_grid, grid_supervisor, initial_demonstrations=0)
    lunar_like = dartil.Dataset()
    steps = {name: getattr(grid_run.data, name) for name in STEP_FIELDS}
    steps["observations"] = np.zeros((len(grid_run.data), 8))
    episodes = {name: getattr(grid_run.data, "episode_" + name) for name in EPISODE_FIELDS}
    lunar_like.extend(steps, episodes)
    with pytest.raises(ValueError, match=r"initial_data's observations are \(8,\)"):
        _grid_run(make_grid, grid_supervisor, initial_data=lunar_like)
    wrong_labels = dartil.Dataset()
    wrong_labels.extend(
        {
            **steps,
            "observations": grid_run.data.observations,
            "labels": np.where(steps["labels"] == 0, 7, steps["labels"]),
        },
        episodes,
    )
    with pytest.raises(
        ValueError,
        match=r"initial_data's labels include \[7\], outside the env's space Discrete\(5\)",
    ):
        _grid_run(make_grid, grid_supervisor, initial_data=wrong_labels)
    with pytest.raises(TypeError, match=r"initial_data must be a dartil\.Dataset"):
        _grid_run(make_grid, grid_supervisor, initial_data=[1, 2])
    with pytest.raises(ValueError, match="missing: rewards"):
        dartil.Dataset().extend({k: v for k, v in steps.items() if k != "rewards"}, episodes)


def test_imitation_layout_column_by_column(tmp_path, grid_run):
    datasets = pytest.importorskip("datasets")
    data = grid_run.data
    path = data.to_imitation(tmp_path / "imitation")
    table = datasets.load_from_disk(str(path))
    # imitation's TrajectoryWithRew as its huggingface_utils writes it.
    assert set(table.column_names) == {"obs", "acts", "infos", "terminal", "rews"}
    assert len(table) == data.n_episodes
    for k, rows in enumerate(data.episode_rows()):
        row = table[k]
        obs = np.asarray(row["obs"])
        assert obs.shape == (len(rows) + 1, 2)
        np.testing.assert_array_equal(obs[:-1], data.observations[rows])
        np.testing.assert_array_equal(obs[-1], data.episode_final_observations[k])
        np.testing.assert_array_equal(row["acts"], data.labels[rows])  # the labels, by default
        np.testing.assert_array_equal(row["rews"], data.rewards[rows])
        assert row["terminal"] is False  # T truncates the Grid World
        infos = [json.loads(text) for text in row["infos"]]
        assert len(infos) == len(rows)
        assert [i["action"] for i in infos] == data.actions[rows].tolist()
        assert [i["state"] for i in infos] == data.infos["state"][rows].tolist()
    executed = datasets.load_from_disk(str(data.to_imitation(tmp_path / "x", acts="actions")))
    np.testing.assert_array_equal(executed[0]["acts"], data.actions[data.episode_rows()[0]])
    with pytest.raises(ValueError, match="acts must be 'labels' or 'actions'"):
        data.to_imitation(tmp_path / "y", acts="both")
    data.to_imitation(tmp_path / "imitation")  # an earlier export is replaced
    assert len(datasets.load_from_disk(str(tmp_path / "imitation"))) == data.n_episodes
    precious = tmp_path / "thesis"
    precious.mkdir()
    (precious / "thesis.tex").write_text("years of work")
    with pytest.raises(FileExistsError, match="is not an earlier dataset export"):
        data.to_imitation(precious)
    assert (precious / "thesis.tex").read_text() == "years of work"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_normalizing_by_a_random_policy(grid_supervisor, make_grid):
    make = partial(gym.make, "CliffWalking-v1", max_episode_steps=50)
    supervisor = dartil.TabularSupervisor.from_env(make())

    def cliff(**kwargs):
        return dartil.train(
            make,
            supervisor,
            LinearSVC(),
            dartil.BehaviorCloning(),
            iterations=1,
            batch_size=2,
            eval_rollouts=4,
            **kwargs,
        )

    run = cliff()
    assert run.supervisor_return < 0 and run.normalization == "random"
    assert run.random_return < run.supervisor_return
    for record in run.history:
        expected = (record.reward - run.random_return) / (run.supervisor_return - run.random_return)
        assert record.normalized_reward == pytest.approx(expected)
    with pytest.warns(RuntimeWarning, match="normalised reward .* is undefined"):
        paper = cliff(normalization="supervisor")
    assert np.isnan(paper.history[-1].normalized_reward)
    grid = _grid_run(make_grid, grid_supervisor, dartil.BehaviorCloning())
    assert grid.normalization == "supervisor" and np.isnan(grid.random_return)
    with pytest.raises(ValueError, match="normalization must be one of"):
        _grid_run(make_grid, grid_supervisor, normalization="minmax")


def test_uniform_noise_is_uniform():
    from dartil.noise import uniform_noise

    box = gym.spaces.Box(np.array([-1.0, 0.0]), np.array([1.0, 4.0]), dtype=np.float64)
    noise = uniform_noise(box)
    n = 20_000
    (draws,) = noise.draw(np.random.default_rng(0), n)
    actions = noise.apply(np.zeros((n, 2)), draws)
    assert np.all(actions >= box.low) and np.all(actions <= box.high)
    # Each component's deciles hold a tenth of the draws each: the standard error of a
    # share is sqrt(p (1 - p) / n); within 5 of them (a constant or a normal fails).
    width = box.high - box.low
    deciles = np.floor((actions - box.low) / width * 10).clip(0, 9).astype(int)
    for column in deciles.T:
        shares = np.bincount(column, minlength=10) / n
        assert np.all(np.abs(shares - 0.1) < 5 * np.sqrt(0.1 * 0.9 / n)), shares
    discrete = uniform_noise(gym.spaces.Discrete(5))
    uniforms, offsets = discrete.draw(np.random.default_rng(1), n)
    (deviations,) = discrete.prepare((uniforms, offsets))
    counts = np.bincount(discrete.apply(np.zeros(n, dtype=np.int64), deviations), minlength=5)
    p = 1 / 5
    assert np.all(np.abs(counts / n - p) < 5 * np.sqrt(p * (1 - p) / n))
    with pytest.raises(ValueError, match="needs finite action bounds"):
        uniform_noise(gym.spaces.Box(-np.inf, np.inf, (2,)))
    # The random policy's rollouts ask no supervisor (a planner or a person need not act).
    from dartil.methods import Behavior
    from dartil.rollout import Purpose, RolloutRequest, collect, episode_seeds

    def never(observations, envs):
        raise AssertionError("the supervisor was asked")

    envs = [gym.make("CartPole-v1") for _ in range(3)]
    behavior = Behavior(1.0, uniform_noise(envs[0].action_space))
    request = RolloutRequest(
        episode_seeds(0, 0, Purpose.BASELINE, 3), behavior, 50, 2, record=False
    )
    assert collect(envs, dartil.supervisors.as_supervisor(never), request).lengths.min() >= 1


def test_frames_on_disk_are_a_dataset_s_own_and_views_are_snapshots(
    tmp_path, make_grid, grid_supervisor, grid_run, monkeypatch
):
    """Two runs sharing a data_dir keep their own frames; a view taken before more data
    comes keeps its rows; a loaded dataset read in place survives a chdir and a save
    over its own file."""
    frames = tmp_path / "frames"
    first = _grid_run(make_grid, grid_supervisor, data_dir=frames)
    _grid_run(make_grid, grid_supervisor, dartil.BehaviorCloning(), data_dir=frames)
    np.testing.assert_array_equal(np.asarray(first.data.observations), grid_run.data.observations)
    view = first.data.observations
    joined = dartil.Dataset(frames)
    joined.append_episodes(first.data, iteration=-1)
    before = joined.observations
    joined.append_episodes(grid_run.data, iteration=-2)
    assert np.asarray(before).shape[0] == len(before) == len(first.data) == len(view)
    path = grid_run.data.save(tmp_path / "grid.data")
    loaded = dartil.Dataset.load(path, observations="disk")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    first.data.save(path)  # another dataset now has that name
    np.testing.assert_array_equal(np.asarray(loaded.observations), grid_run.data.observations)


def test_minari_export_of_dict_observations_asks_for_the_flat_space(tmp_path, monkeypatch):
    """dartil flattens a Dict observation: the export refuses the Dict space before Minari
    writes anything, and with the flat space it reads back."""
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    sys.path.insert(0, str(Path(__file__).parent / "plugins"))
    try:
        import dartil_test_plugin as plugin
    finally:
        sys.path.pop(0)
    env_id = "dartil-test/DictCartPole-v0"
    run = dartil.train(
        env_id, plugin.dict_balance, LogisticRegression(), dartil.BehaviorCloning(),
        iterations=1, batch_size=1, eval_rollouts=1,
    )  # fmt: skip
    env = gym.make(env_id)  # (its entry point is a function: Minari cannot record the env)
    spaces = {"observation_space": env.observation_space, "action_space": env.action_space}
    with pytest.raises(ValueError, match="observation space is Dict, which dartil stores flat"):
        run.data.to_minari("dartil/dict-v0", **spaces)
    assert not (tmp_path / "minari").exists() or not any((tmp_path / "minari").rglob("*.json"))
    flat = gym.spaces.flatten_space(env.observation_space)
    run.data.to_minari("dartil/dict-v0", **{**spaces, "observation_space": flat})
    back = dartil.Dataset.from_minari("dartil/dict-v0")
    np.testing.assert_array_equal(
        back.labels, run.data.labels[np.concatenate(run.data.episode_rows())]
    )


def test_a_dataset_refuses_steps_of_another_shape(grid_run):
    """Another env's frames would make a file that cannot be read back: refused, and the
    dataset is as it was."""
    data = dartil.Dataset()
    steps = {name: getattr(grid_run.data, name) for name in STEP_FIELDS}
    episodes = {name: getattr(grid_run.data, "episode_" + name) for name in EPISODE_FIELDS}
    data.extend(steps, episodes)
    n = len(data)
    wider = {**steps, "observations": np.zeros((len(grid_run.data), 3))}
    with pytest.raises(ValueError, match=r"observations of shape \(3,\) per step, but this"):
        data.extend(wider, episodes)
    assert len(data) == n


def test_a_minari_export_that_cannot_be_made_leaves_its_id_free(
    tmp_path, monkeypatch, grid_run, make_grid
):
    """Each refusal comes before Minari writes anything; a failure inside Minari removes
    its partial dataset; the id then takes the dataset."""
    minari = pytest.importorskip("minari")
    minari_utils = importlib.import_module("minari.utils")
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    data, spec = grid_run.data, make_grid().spec
    refused = (
        ("dartil/grid-v0", {"env": "CartPole-v1"}, r"the dataset's observations are \(2,\)"),
        ("dartil/grid-v0", {}, "give env="),
        ("dartil/grid", {"env": spec}, "dataset_id must be of the form .*'dartil/grid'"),
        ("has space-v0", {"env": spec}, "dataset_id must be of the form"),
    )
    for dataset_id, options, message in refused:
        with pytest.raises(ValueError, match=message):
            data.to_minari(dataset_id, **options)
        assert not list(root.rglob("*")), dataset_id

    def broken(*args, **kwargs):
        raise RuntimeError("Minari failed midway")

    with monkeypatch.context() as patch:
        patch.setattr(minari_utils, "_generate_dataset_metadata", broken)
        with pytest.raises(RuntimeError, match="midway"):
            data.to_minari("dartil/grid-v0", env=spec)
    assert not (root / "dartil" / "grid-v0").exists()
    data.to_minari("dartil/grid-v0", env=spec)
    assert len(minari.load_dataset("dartil/grid-v0")) == data.n_episodes
    with pytest.raises(ValueError, match="'dartil/grid-v0' exists already"):
        data.to_minari("dartil/grid-v0", env=spec)
    minari.list_local_datasets()  # (no broken directory left to trip it)


def test_parts_of_other_dtypes_are_kept_whole_in_a_file(tmp_path, grid_run):
    """A dataset whose parts differ in dtype (uint8 then int64 observations, float32 then
    float64) is saved in their common dtype: nothing is cast down to the first part's."""
    source = grid_run.data
    steps = {name: getattr(source, name) for name in STEP_FIELDS}
    episodes = {name: getattr(source, "episode_" + name) for name in EPISODE_FIELDS}
    for small, large, values in (
        (np.uint8, np.int64, (300, -1)),
        (np.float32, np.float64, (1e-50, 0.1234567890123)),
    ):
        data = dartil.Dataset()
        first = {**steps, "observations": steps["observations"].astype(small)}
        data.extend(first, episodes)
        wide = steps["observations"].astype(large)
        wide[0, :2] = values
        later = {**episodes, "iteration": episodes["iteration"] + 100}
        data.extend({**steps, "iterations": steps["iterations"] + 100, "observations": wide}, later)
        back = dartil.Dataset.load(data.save(tmp_path / f"{small.__name__}.data"))
        assert back.observations.dtype == large
        np.testing.assert_array_equal(back.observations, np.asarray(data.observations))
        np.testing.assert_array_equal(back.observations[len(source)], wide[0])


def test_an_episode_cannot_be_added_twice(grid_run):
    """Two episodes of one (iteration, index) would interleave their steps: refused, and
    the dataset is as it was."""
    data = dartil.Dataset()
    data.append_episodes(grid_run.data, iteration=0)
    n = len(data)
    with pytest.raises(ValueError, match=r"episodes \(iteration 0, episode 0\).* already"):
        data.append_episodes(grid_run.data, iteration=0)
    assert len(data) == n
    copied = pickle.loads(pickle.dumps(data))  # (a checkpoint's: it knows its episodes too)
    with pytest.raises(ValueError, match=r"episodes \(iteration 0, episode 0\).* already"):
        copied.append_episodes(grid_run.data, iteration=0)
    data.append_episodes(grid_run.data, iteration=1)
    assert [len(rows) for rows in data.episode_rows()] == 2 * list(grid_run.data.episode_length)


def test_a_dataset_names_the_env_it_came_from_and_other_envs_are_warned_of(
    tmp_path, grid_run, make_grid, grid_supervisor
):
    """Data of another layout (the same shapes and ranges) is named in a warning, by the
    env it was collected on, recorded in its file; an option given at its default is
    the same env."""
    source = grid_run.data.source
    assert source["env"] == "dartil/GridWorld-v0" and source["env_kwargs"]["layout_seed"] == 1
    back = dartil.Dataset.load(grid_run.data.save(tmp_path / "grid.data"))
    assert back.source == source

    def run_on(make_env):
        return dartil.train(
            make_env, grid_supervisor, LinearSVC(), dartil.DAgger(),
            iterations=1, batch_size=1, eval_rollouts=1, initial_data=back,
        )  # fmt: skip

    other = partial(gym.make, "dartil/GridWorld-v0", layout_seed=4)
    difference = "collected on 'dartil/GridWorld-v0' with layout_seed=1; this one has layout_seed=4"
    with pytest.warns(RuntimeWarning, match=difference):
        run_on(other)
    same = partial(gym.make, "dartil/GridWorld-v0", layout_seed=1, horizon=70)  # (T's default)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert run_on(same).history[0].demonstrations > 0
        back.source = None  # (a file of an earlier dartil: its spaces are all there is)
        assert run_on(other).history


def test_dataset_export_and_import_from_the_cli(tmp_path):
    """`dartil dataset info / export --format minari / import`: the round trip keeps
    each episode's steps and the env it was collected in (its time limit included)."""
    pytest.importorskip("minari")
    from tests.forked_cli import DARTIL, run_cli

    env = {**os.environ, "MINARI_DATASETS_PATH": str(tmp_path / "minari")}

    def dartil_cli(*args):
        return run_cli([DARTIL, *args], cwd=tmp_path, env=env, timeout=300)

    trained = dartil_cli(
        "train", "--env-arg", "max_episode_steps=40", "--iterations", "1", "--batch-size",
        "2", "--eval-rollouts", "2", "--save-data", "d.npz",
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    info = dartil_cli("dataset", "info", "d.npz")
    assert "3 episodes" in info.stdout and "max_episode_steps" in info.stdout
    exported = dartil_cli(
        "dataset", "export", "d.npz", "--format", "minari", "--to", "dartil/grid-v0"
    )
    assert exported.returncode == 0, exported.stderr
    imported = dartil_cli("dataset", "import", "dartil/grid-v0", "--out", "back.npz")
    assert imported.returncode == 0, imported.stderr
    again = dartil_cli("dataset", "import", "dartil/grid-v0", "--out", "back.npz")
    assert again.returncode == 2 and "--out back.npz exists" in again.stderr
    first, back = Dataset.load(tmp_path / "d.npz"), Dataset.load(tmp_path / "back.npz")
    assert back.source == first.source and back.source["env_kwargs"]["max_episode_steps"] == 40
    for rows, rows_back in zip(first.episode_rows(), back.episode_rows(), strict=True):
        np.testing.assert_array_equal(first.labels[rows], back.labels[rows_back])
        np.testing.assert_array_equal(first.observations[rows], back.observations[rows_back])
    missing = dartil_cli(
        "dataset", "export", "d.npz", "--format", "imitation", "--to", "i", "--env", "x"
    )
    assert missing.returncode == 2 and "--env applies to --format minari" in missing.stderr


@pytest.mark.parametrize(
    ("offset", "value"),
    [(10, b"\x63\x00"), (8, b"\x01\x00")],  # compression method 99; the "encrypted" flag
    ids=["compression", "encrypted"],
)
def test_a_damaged_member_header_is_one_line(tmp_path, make_grid, grid_supervisor, offset, value):
    """A member whose central-directory entry names a compression method zipfile lacks,
    or says it is encrypted (what the fuzz test found), is a DatasetFileError naming the
    file, not zipfile's NotImplementedError or RuntimeError."""
    run = dartil.train(
        make_grid, grid_supervisor, LinearSVC(), dartil.BehaviorCloning(),
        iterations=1, batch_size=1, eval_rollouts=1,
    )  # fmt: skip
    path = run.data.save(tmp_path / "d.npz")
    raw = bytearray(path.read_bytes())
    entry = raw.index(b"PK\x01\x02")  # the first member's central-directory entry
    raw[entry + offset : entry + offset + 2] = value
    path.write_bytes(bytes(raw))
    with pytest.raises(DatasetFileError, match="not a complete dartil dataset file"):
        Dataset.load(path)


def test_a_subsampled_dataset_survives_the_minari_round_trip(tmp_path, monkeypatch, make_grid):
    """Episodes that keep every 7th step (the MuJoCo protocol's ``subsample``): Minari's
    episodes hold those steps; read back, each episode has its own steps' t and its
    full length, in the exported rows' order."""
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    run = dartil.train(
        make_grid, dartil.TabularSupervisor.from_env(make_grid()), LinearSVC(),
        dartil.DAgger(), iterations=2, batch_size=3, eval_rollouts=1, subsample=7, seed=0,
    )  # fmt: skip
    data = run.data
    data.to_minari("dartil/grid-kept-v0", env=make_grid().spec)
    back = dartil.Dataset.from_minari("dartil/grid-kept-v0")
    for name in ("observations", "labels", "actions", "actors", "iterations", "episodes"):
        np.testing.assert_array_equal(getattr(back, name), getattr(data, name))
    np.testing.assert_array_equal(back.steps, data.steps)
    np.testing.assert_array_equal(back.episode_length, data.episode_length)
    assert len(back) < int(back.episode_length.sum())  # (only the kept steps)
