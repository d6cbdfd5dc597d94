"""The aggregate on disk: frames read by row, bit-exact, streamed a minibatch at a time."""

import os
import pickle
from functools import partial

import gymnasium as gym
import numpy as np
import pytest
from sklearn.svm import LinearSVC

import dartil
from dartil.data import Dataset, FrameFile, FrameStore


def test_frame_store_indexes_like_one_array():
    rng = np.random.default_rng(0)
    parts = [rng.integers(0, 256, (n, 4, 3), dtype=np.uint8) for n in (5, 1, 7)]
    whole = np.concatenate(parts)
    store = FrameStore(parts)
    assert len(store) == 13 and store.shape == (13, 4, 3) and store.dtype == np.uint8
    index = np.array([12, 0, 5, 6, 5, -1])
    np.testing.assert_array_equal(store[index], whole[index])
    np.testing.assert_array_equal(store[3:9], whole[3:9])
    np.testing.assert_array_equal(store[7], whole[7])
    np.testing.assert_array_equal(np.asarray(store), whole)
    with pytest.raises(IndexError):
        store[np.array([13])]


def test_frame_file_reads_rows_without_loading_the_file(tmp_path):
    rng = np.random.default_rng(1)
    whole = rng.integers(0, 256, (9, 5, 4), dtype=np.uint8)
    np.save(tmp_path / "rows.npy", whole)
    rows = FrameFile(tmp_path / "rows.npy")
    assert len(rows) == 9 and rows.shape == whole.shape and rows.dtype == np.uint8
    np.testing.assert_array_equal(rows[[8, 0, 3, 3]], whole[[8, 0, 3, 3]])
    np.testing.assert_array_equal(np.asarray(rows), whole)
    # It pickles without its descriptor, and reads again after.
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(rows))[[2]], whole[[2]])
    with pytest.raises(IndexError, match="row 9 out of range"):
        rows[[9]]
    mixed = FrameStore([rows, whole[:2]])  # files and in-memory parts together
    np.testing.assert_array_equal(mixed[[10, 0]], np.concatenate([whole, whole[:2]])[[10, 0]])
    floats = rng.random((3, 2))
    np.save(tmp_path / "floats.npy", floats)
    np.testing.assert_array_equal(FrameFile(tmp_path / "floats.npy")[[2, 1]], floats[[2, 1]])


def test_on_disk_dataset_round_trips_bit_exactly(tmp_path, make_grid, grid_supervisor):
    def run(**kwargs):
        return dartil.train(
            make_grid,
            grid_supervisor,
            LinearSVC(),
            dartil.DART(0.5),
            iterations=2,
            batch_size=3,
            eval_rollouts=3,
            **kwargs,
        )

    memory, disk = run(), run(data_dir=tmp_path / "frames")
    assert memory.history == disk.history
    assert isinstance(disk.data.observations, FrameStore)
    np.testing.assert_array_equal(np.asarray(disk.data.observations), memory.data.observations)
    assert disk.data.observations.dtype == memory.data.observations.dtype
    assert len(list((tmp_path / "frames").glob("observations-*.npy"))) == 3  # one per batch
    assert not list((tmp_path / "frames").glob(".*.tmp"))


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="reads /proc/self/fd")
def test_frame_files_are_synced_before_they_appear(tmp_path, monkeypatch):
    """A checkpoint may name a frame file as soon as it exists: its bytes must be on the
    disk by then, not only in the page cache (a power cut would leave it empty)."""
    synced, fsync = [], os.fsync

    def recording_fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        fsync(fd)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    data = Dataset(tmp_path)
    frames = np.arange(24, dtype=np.uint8).reshape(2, 3, 4)
    stored = data._store("observations", frames)
    assert synced and all(os.path.dirname(name) == str(tmp_path) for name in synced)
    assert not os.path.exists(synced[-1])  # the temporary file, renamed since
    np.testing.assert_array_equal(np.asarray(stored), frames)


def test_driving_frames_stream_to_the_cnn_once_per_epoch(tmp_path):
    pytest.importorskip("torch")
    from dartil.envs.driving import PlannerSupervisor
    from dartil.learners import CNNClassifier

    make = partial(gym.make, "dartil/Driving-v0", image_size=24, pixels_per_meter=1.0)
    run = dartil.train(
        make,
        PlannerSupervisor(depth=2, hold=4),
        CNNClassifier(epochs=1),
        dartil.BehaviorCloning(),
        iterations=1,
        batch_size=3,
        eval_rollouts=2,
        data_dir=tmp_path,
    )
    frames = run.data.observations
    assert isinstance(frames, FrameStore) and frames.dtype == np.uint8

    model = CNNClassifier(epochs=3, batch_size=16, random_state=0)
    seen = []
    original = model._batch

    def spy(images, index):
        assert images is frames  # never loaded whole, never converted to float
        seen.append(np.asarray(index).copy())
        return original(images, index)

    model._batch = spy
    model.fit(frames, run.data.labels)
    per_epoch = np.concatenate(seen).reshape(3, -1)
    for epoch in per_epoch:
        np.testing.assert_array_equal(np.sort(epoch), np.arange(len(frames)))


def test_episode_rows_hold_only_an_episodes_kept_steps(make_grid, grid_supervisor):
    """With every 7th step kept (``subsample``) an episode's stored rows are fewer than its
    length: each episode's rows are its own, in time order, and every row is one's."""
    run = dartil.train(
        make_grid, grid_supervisor, LinearSVC(), dartil.BehaviorCloning(), iterations=2,
        batch_size=3,
        eval_rollouts=1, subsample=7, seed=0,
    )  # fmt: skip
    data = run.data
    rows = data.episode_rows()
    assert sum(map(len, rows)) == len(data) < int(data.episode_length.sum())
    for k, episode in enumerate(rows):
        assert (data.iterations[episode] == data.episode_iteration[k]).all()
        assert (data.episodes[episode] == data.episode_index[k]).all()
        assert (np.diff(data.steps[episode]) > 0).all()
