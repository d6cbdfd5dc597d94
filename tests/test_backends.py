"""Collection backends: identical results, worker faults, errors that name the episode."""

import os
import re
import signal
import subprocess
import sys
import threading
import time
from functools import partial
from pathlib import Path
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
from sklearn.svm import LinearSVC

import dartil
import dartil.learners
from dartil.backends import BackendConfig, CollectionError, Pace, ProcessBackend, make_backend
from dartil.methods import Behavior
from dartil.rollout import Purpose, RolloutError, RolloutRequest, episode_seeds


def _run(make_grid, supervisor, learner=None, method=None, **kwargs):
    return dartil.train(
        make_grid,
        supervisor,
        LinearSVC() if learner is None else learner,
        dartil.DART(0.5, estimation_rollouts=3) if method is None else method,
        iterations=2,
        batch_size=5,
        eval_rollouts=4,
        **kwargs,
    )


def _bc_once(make_grid, supervisor, **kwargs):
    """One iteration of behaviour cloning with a LinearSVC: the runs the fault tests need."""
    return dartil.train(
        make_grid, supervisor, LinearSVC(), dartil.BehaviorCloning(), iterations=1, **kwargs
    )


def _same(a, b):
    assert a.history == b.history
    for name in ("observations", "labels", "actions", "actors", "episodes", "steps"):
        np.testing.assert_array_equal(getattr(a.data, name), getattr(b.data, name))


@pytest.fixture(scope="module")
def serial_run(make_grid, grid_supervisor):
    return _run(make_grid, grid_supervisor)


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_processes_give_the_serial_result(make_grid, grid_supervisor, serial_run, workers):
    _same(serial_run, _run(make_grid, grid_supervisor, backend=BackendConfig("processes", workers)))


def _fine(backend):
    """``backend`` cutting every call after its second (the first is not measured) into
    as many chunks as its pace allows (4 a worker), however short the call."""
    backend.pace = Pace(chunk_seconds=1e-9, per_worker=4)
    return backend


def test_pace_cuts_long_calls_into_chunks_a_free_worker_takes():
    default = Pace()
    default.observe(20, 2, seconds=9.0)
    default.observe(20, 2, seconds=1.0)
    assert default.parts(20, 2) == 2  # by default one share each, whatever was measured
    pace = Pace(per_worker=4)  # chunks of about 0.1 s, at most 4 a worker
    assert pace.parts(20, 2) == 2  # nothing measured yet: one share each
    pace.observe(20, 2, seconds=9.0)  # the first call: the workers' start-up, not used
    assert pace.seconds_per_episode is None and pace.parts(20, 2) == 2
    pace.observe(20, 2, seconds=1.0)  # 0.1 s an episode in one worker
    assert pace.seconds_per_episode == pytest.approx(0.1)
    assert pace.parts(20, 2) == 8  # 2 s of work would be 20 chunks: capped at 4 a worker
    assert pace.parts(3, 2) == 3  # never more chunks than episodes
    assert pace.parts(20, 1) == 1
    pace.observe(20, 2, seconds=0.004)  # a Grid World call: 0.4 ms an episode
    assert pace.parts(20, 2) == 2  # 8 ms of work in all: one share each
    with pytest.raises(ValueError, match="per_worker must be a positive integer, got 0"):
        Pace(per_worker=0)
    with pytest.raises(ValueError, match="chunks_per_worker must be a positive integer, got 0"):
        BackendConfig("processes", 2, chunks_per_worker=0)
    with pytest.raises(ValueError, match="chunks_per_worker applies to backend='processes'"):
        BackendConfig("serial", chunks_per_worker=2)
    assert BackendConfig("ray", 2, chunks_per_worker=3).make().pace == Pace(per_worker=3)


def test_fine_chunks_give_the_serial_result(make_grid, grid_supervisor, serial_run):
    backend = _fine(ProcessBackend(workers=2))
    with backend:
        _same(serial_run, _run(make_grid, grid_supervisor, backend=backend))
        assert backend.pace.parts(5, 2) == 5  # (the run's later calls were cut this fine)


def test_a_worker_keeps_one_view_per_chunk_and_closes_stale_ones():
    """The transport's slots, worker side and driver side in one process: a chunk's
    frames go into its slot once the driver has one, a view is kept per chunk index, and
    a view of a slot the driver replaced is closed."""
    from types import SimpleNamespace

    from dartil.backends import shared

    transport = shared.Transport()

    def call(chunk: int, mib: int, value: int):
        frames = np.full((mib, 1 << 20), value, np.uint8)
        sent = SimpleNamespace(observations=frames)
        delivery = transport.delivery(chunk)
        shared.send(sent, delivery)
        in_slot = sent.observations.in_slot
        got = transport.receive(delivery, sent)
        np.testing.assert_array_equal(got.observations, frames)
        transport.release([got])
        return in_slot

    try:
        assert not call(0, 2, 1) and not call(1, 2, 2)  # no slots yet: new blocks
        assert call(0, 2, 3) and call(1, 1, 4)  # then each chunk's slot (2.5 MiB)
        first = transport.delivery(0).slot[0]
        assert shared._ATTACHED[0].name == first
        assert not call(0, 3, 5)  # too big for the slot: a new block, the slot grown
        assert transport.delivery(0).slot[0] != first
        shared.forget_stale(transport.delivery(0).live)  # what the next task's send does
        assert first not in {view.name for view in shared._ATTACHED.values()}
        assert shared._ATTACHED[1].name == transport.delivery(1).slot[0]  # still live: kept
        assert call(0, 3, 6)  # into the grown slot
    finally:
        shared.forget_stale(frozenset())
        transport.close()


class _Pid(gym.Wrapper):
    """Says in each step's info which process stepped it."""

    def step(self, action):
        observation, reward, terminated, truncated, info = self.env.step(action)
        return observation, reward, terminated, truncated, {**info, "pid": os.getpid()}


def _pid_grid():
    return _Pid(gym.make("dartil/GridWorld-v0", layout_seed=1))


class FirstEpisodeSlow:
    """The grid supervisor, slowed down while episode 0 of a batch runs in its chunk."""

    def __init__(self, inner, delay):
        self.inner, self.delay, self.slow_env = inner, delay, None

    def episode_start(self, episode, env, seed):
        if episode == 0:
            self.slow_env = env
        elif env is self.slow_env:
            self.slow_env = None  # (the env episode 0 had now runs another)

    def act(self, observations, envs):
        if any(env is self.slow_env for env in envs):
            time.sleep(self.delay)
        return self.inner.act(observations, envs)


def _who_rolled_out(backend, grid_supervisor) -> dict[int, set[int]]:
    """pid -> the episodes it rolled out, in the third of three calls of 8 episodes with a
    slow episode 0 (the first starts the workers, the second measures the pace)."""
    backend.start(_pid_grid, FirstEpisodeSlow(grid_supervisor, delay=0.02))
    request = RolloutRequest(
        episode_seeds(0, 0, Purpose.TRAIN, 8), Behavior(beta=1.0), 70, gym.spaces.Discrete(5)
    )
    backend.rollouts(request)
    backend.rollouts(request)
    batch = backend.rollouts(request)
    workers: dict[int, set[int]] = {}
    for pid, episode in zip(batch.infos["pid"], batch.episodes, strict=True):
        workers.setdefault(int(pid), set()).add(int(episode))
    return workers


def test_a_free_worker_takes_the_next_chunk(grid_supervisor):
    """With one share each, the worker with the slow episode 0 would also have 2, 4 and 6;
    with chunks, the other worker takes every chunk while episode 0 runs (1.4 s)."""
    with _fine(ProcessBackend(workers=2)) as backend:
        workers = _who_rolled_out(backend, grid_supervisor)
    assert sorted(map(sorted, workers.values())) == [[0], [1, 2, 3, 4, 5, 6, 7]]


@pytest.mark.parametrize("observation", ["state", "image"])
def test_driving_is_identical_across_backends(observation):
    """Images (over 1 MiB a chunk) travel back through shared memory; nothing leaks. Also
    in as many chunks as the pace allows (the smaller ones pickled)."""
    from dartil.envs.driving import PlannerSupervisor

    make = partial(gym.make, "dartil/Driving-v0", observation=observation, image_size=64)
    learner = LinearSVC() if observation == "state" else dartil.learners.CNNClassifier(epochs=1)

    def run(**kwargs):
        return dartil.train(
            make,
            PlannerSupervisor(depth=2, hold=4),
            learner,
            dartil.BehaviorCloning(),
            iterations=2,
            batch_size=8,
            eval_rollouts=2,
            **kwargs,
        )

    before = _shared_blocks()
    serial, parallel = run(), run(backend=BackendConfig("processes", 2))
    _same(serial, parallel)
    with _fine(ProcessBackend(workers=2)) as backend:  # up to 8 chunks, each its own slot
        _same(serial, run(backend=backend))
    if observation == "image":
        assert parallel.data.observations.nbytes > 2 << 20
        assert parallel.data.observations.dtype == np.uint8
    assert _shared_blocks() <= before


def _shared_blocks() -> set[str]:
    """The shared-memory blocks dartil makes (``dartil_*``) or Python's SharedMemory
    names (``psm_*``); not the semaphores other libraries leave there (scikit-learn's
    ``sem.loky-*``)."""
    if not os.path.isdir("/dev/shm"):
        return set()
    return {name for name in os.listdir("/dev/shm") if name.startswith(("dartil_", "psm_"))}


def test_a_worker_that_dies_after_writing_its_frames_leaves_no_block(tmp_path):
    """A worker killed between writing its frames into a new block and returning its batch:
    the chunk is re-run, the result is unchanged, and the block is unlinked at once (not
    only when the driver ends, by the resource tracker)."""
    from dartil.envs.driving import PlannerSupervisor

    driver, flag = os.getpid(), str(tmp_path / "died")

    def make():
        if os.getpid() != driver:  # in a worker: die once, right after the first write
            from dartil.backends import shared

            share = shared.share

            def share_then_die(array, delivery):
                written = share(array, delivery)
                try:
                    os.close(os.open(flag, os.O_CREAT | os.O_EXCL))
                except FileExistsError:
                    return written
                os.kill(os.getpid(), signal.SIGKILL)

            shared.share = share_then_die
        return gym.make("dartil/Driving-v0", observation="image", image_size=64)

    def run(**kwargs):
        return dartil.train(
            make,
            PlannerSupervisor(depth=2, hold=4),
            dartil.learners.CNNClassifier(epochs=1),
            dartil.BehaviorCloning(),
            iterations=1,
            batch_size=8,
            eval_rollouts=2,
            **kwargs,
        )

    before = _shared_blocks()
    backend = ProcessBackend(workers=2)
    try:
        parallel = run(backend=backend)
        assert os.path.exists(flag), "no worker died"
        assert _shared_blocks() <= before | {
            os.path.basename(block._name) for block in backend._transport._slots.values()
        }
    finally:
        backend.close()
    assert _shared_blocks() <= before
    _same(run(), parallel)


class SlowSupervisor:
    """The grid supervisor, slowed down so that a test can kill a worker mid-iteration."""

    def __init__(self, inner, delay):
        self.inner, self.delay = inner, delay

    def act(self, observations, envs):
        time.sleep(self.delay)
        return self.inner.act(observations, envs)

    def expected_return(self, horizon):
        return self.inner.expected_return(horizon)


def test_a_killed_worker_changes_nothing(make_grid, grid_supervisor, serial_run):
    backend = ProcessBackend(workers=2)
    killed = []

    def kill_one_worker():
        time.sleep(1.0)  # inside the first iterations' collection
        pid = backend.worker_pids()[0]
        os.kill(pid, signal.SIGKILL)
        killed.append(time.monotonic())

    supervisor = SlowSupervisor(
        grid_supervisor, delay=0.01
    )  # about 5 s of collection: the kill lands mid-run
    backend.start(make_grid, supervisor)
    backend.worker_pids()  # the workers exist before the killer looks for them
    killer = threading.Thread(target=kill_one_worker)
    killer.start()
    try:
        run = _run(make_grid, supervisor, backend=backend)
        ended = time.monotonic()
    finally:
        killer.join()
        backend.close()
    assert killed and killed[0] < ended, "the kill did not land while the run went on"
    _same(serial_run, run)


def _raise_on_start_plus_one(observations, envs):
    """Raises for the episode whose agent first reaches the cell right of the start."""
    for env in envs:
        inner = env.unwrapped
        if inner.s == inner.state_index(inner.start[0] + 1, inner.start[1]):
            raise KeyError("no label for this state")
    return np.full(len(envs), 1)  # always Right


@pytest.mark.parametrize("backend", ["serial", "processes"])
def test_exception_in_a_worker_surfaces_with_its_episode(make_grid, backend):
    with pytest.raises(RolloutError) as raised:
        _bc_once(
            make_grid,
            _raise_on_start_plus_one,
            batch_size=3,
            initial_demonstrations=3,
            backend=BackendConfig(backend, None if backend == "serial" else 2),
        )
    message = str(raised.value)
    assert "supervisor raised KeyError: 'no label for this state'" in message
    assert re.search(r"at step 1 of episode \d+\n", message), message
    assert "Traceback" in message


def test_unpicklable_supervisor_is_refused_clearly(make_grid):
    import threading

    lock = threading.Lock()  # no pickler sends a lock

    def holds_a_lock(observations, envs):
        with lock:
            return np.zeros(len(envs), int)

    with pytest.raises(TypeError, match="picklable by cloudpickle"):
        _bc_once(make_grid, holds_a_lock, batch_size=1, backend=BackendConfig("processes", 2))


def test_lambdas_and_closures_travel_to_worker_processes(make_grid, grid_supervisor):
    offset = 0  # a closure over a local

    def closure(observations, envs):
        return grid_supervisor.act(observations, envs) + offset

    def run(backend):
        return _bc_once(
            lambda: make_grid(),
            closure,
            batch_size=3,
            backend=BackendConfig(backend, None if backend == "serial" else 2),
        )

    assert run("processes").history == run("serial").history


def _refuse_to_load():
    raise ImportError("this supervisor cannot be loaded here")


class Unloadable:
    """Pickles fine, fails to unpickle: a supervisor whose worker cannot start."""

    def act(self, observations, envs):
        return np.zeros(len(envs), dtype=int)

    def __reduce__(self):
        return (_refuse_to_load, ())


def test_a_worker_that_cannot_start_says_why(make_grid):
    with pytest.raises(CollectionError, match="could not start: ImportError: this supervisor"):
        _bc_once(make_grid, Unloadable(), batch_size=2, backend=BackendConfig("processes", 2))


def test_bad_backend_arguments():
    with pytest.raises(ValueError, match="backend must be one of"):
        make_backend("threads")
    with pytest.raises(ValueError, match="backend must be one of"):
        BackendConfig("thread")
    with pytest.raises(ValueError, match="workers must be a positive integer, got -1"):
        BackendConfig("ray", workers=-1)
    assert isinstance(make_backend(BackendConfig("processes", 2)), ProcessBackend)
    with pytest.raises(ValueError, match="workers must be a positive integer, got 0"):
        make_backend("processes", workers=0)
    with pytest.raises(ValueError, match="address applies to backend='ray' only"):
        make_backend("processes", address="auto")


def _suicidal(observations, envs):
    os.kill(os.getpid(), signal.SIGKILL)


def test_processes_that_keep_dying_give_a_clear_error(make_grid, grid_supervisor):
    with pytest.raises(CollectionError, match="worker processes kept dying"):
        _bc_once(make_grid, _suicidal, batch_size=2, backend=BackendConfig("processes", 2))


# -- Ray ------------------------------------------------------------------------------------
ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def local_ray():
    import sys

    # Ray workers cannot import this test module: ship its supervisors by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    # (address="local": a cluster or a stale cluster file elsewhere cannot fail the suite)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_ray_gives_the_serial_result(local_ray, make_grid, grid_supervisor, serial_run):
    _same(serial_run, _run(make_grid, grid_supervisor, backend=BackendConfig("ray", 2)))


class _FirstStepMarker:
    """A supervisor with per-episode state: at each episode's first step it answers
    ``(episode + seed) % 5`` (set by the episode_start hook), then the optimal action."""

    def __init__(self, supervisor):
        self.supervisor = supervisor
        self.first: dict[int, int] = {}

    def episode_start(self, episode, env, seed):
        self.first[id(env)] = (episode + seed) % 5

    def act(self, observations, envs):
        actions = self.supervisor.act(observations, envs)
        for i, env in enumerate(envs):
            marked = self.first.pop(id(env), None)
            if marked is not None:
                actions[i] = marked
        return actions


@pytest.mark.parametrize("backend", ["serial", "processes", "ray"])
def test_stateful_supervisors_are_told_each_episode_start(
    local_ray, make_grid, grid_supervisor, backend
):
    def run(name):
        return _run(
            make_grid,
            _FirstStepMarker(grid_supervisor),
            backend=BackendConfig(name, None if name == "serial" else 2),
        )

    result = run(backend)
    data = result.data
    first = data.steps == 0
    starts = {
        (i, e): s
        for i, e, s in zip(
            data.episode_iteration, data.episode_index, data.episode_seed, strict=True
        )
    }
    expected = [
        (e + starts[i, e]) % 5
        for i, e in zip(data.iterations[first], data.episodes[first], strict=True)
    ]
    np.testing.assert_array_equal(data.labels[first], expected)
    if backend != "serial":
        assert result.history == run("serial").history


def test_ray_surfaces_worker_exceptions(local_ray, make_grid):
    with pytest.raises(RolloutError, match="supervisor raised KeyError") as raised:
        _bc_once(
            make_grid,
            _raise_on_start_plus_one,
            batch_size=3,
            initial_demonstrations=3,
            backend=BackendConfig("ray", 2),
        )
    # The worker's own error, one line, as on the other backends (not Ray's coloured
    # traceback of the actor).
    message = str(raised.value)
    assert message.startswith("the supervisor raised KeyError") and "\x1b" not in message


def test_ray_with_fine_chunks_gives_the_serial_result(
    local_ray, make_grid, grid_supervisor, serial_run
):
    backend = _fine(make_backend("ray", 2))
    try:
        _same(serial_run, _run(make_grid, grid_supervisor, backend=backend))
    finally:
        backend.close()


def test_a_free_ray_actor_takes_the_next_chunk(local_ray, grid_supervisor):
    """An actor holds one chunk in hand beside the one it runs: the slow one has chunk 2
    waiting behind episode 0, and the other takes every chunk after."""
    backend = _fine(make_backend("ray", 2))
    try:
        workers = _who_rolled_out(backend, grid_supervisor)
    finally:
        backend.close()
    assert sorted(map(sorted, workers.values())) == [[0, 2], [1, 3, 4, 5, 6, 7]]


def test_a_killed_ray_actor_changes_nothing(local_ray, make_grid, grid_supervisor, serial_run):
    from dartil.backends import RayBackend

    backend = RayBackend(workers=2)
    supervisor = SlowSupervisor(
        grid_supervisor, delay=0.01
    )  # about 5 s of collection: the kill lands mid-run
    backend.start(make_grid, supervisor)
    pids = backend.worker_pids()
    killed = []

    def kill_one_actor():
        time.sleep(1.0)
        os.kill(pids[0], signal.SIGKILL)
        killed.append(time.monotonic())

    killer = threading.Thread(target=kill_one_actor)
    killer.start()
    try:
        run = _run(make_grid, supervisor, backend=backend)
        ended = time.monotonic()
    finally:
        killer.join()
        backend.close()
    assert killed and killed[0] < ended, "the kill did not land while the run went on"
    _same(serial_run, run)


def _grid_request(episodes=4):
    return RolloutRequest(
        episode_seeds(0, 0, Purpose.TRAIN, episodes), Behavior(), 70, 5, record=True
    )


def test_every_ray_actor_lost_between_calls_is_replaced_or_named(
    local_ray, make_grid, grid_supervisor
):
    from dartil.backends import RayBackend

    backend = RayBackend(workers=2)
    backend.start(make_grid, grid_supervisor)
    try:
        expected = backend.rollouts(_grid_request())
        for pid in backend.worker_pids():
            os.kill(pid, signal.SIGKILL)  # both actors, between two calls
        time.sleep(1.0)
        # Their CPUs are free again: the next call starts new actors and gives the same.
        again = backend.rollouts(_grid_request())
        np.testing.assert_array_equal(again.observations, expected.observations)
        assert len(backend.worker_pids()) == 2
        # Now every CPU is taken by someone else's actors and ours are killed: one line.
        blockers = [_Blocker.remote() for _ in range(2)]
        for pid in backend.worker_pids():
            os.kill(pid, signal.SIGKILL)
        ray.get([b.ready.remote() for b in blockers])
        with pytest.raises(CollectionError, match=r"lost every rollout worker and has no CPU"):
            backend.rollouts(_grid_request())
    finally:
        for blocker in locals().get("blockers", []):
            ray.kill(blocker)
        backend.close()


@ray.remote(num_cpus=1)
class _Blocker:
    def ready(self):
        return True


def test_an_address_is_refused_while_ray_runs(local_ray, make_grid, grid_supervisor):
    from dartil.backends import RayBackend

    with pytest.raises(ValueError, match="Ray is already running in this process"):
        RayBackend(workers=1, address="auto").start(make_grid, grid_supervisor)


def test_a_lost_ray_cluster_gives_a_clear_error(local_ray, make_grid, grid_supervisor):
    from dartil.backends import RayBackend

    backend = RayBackend(workers=2)
    backend.start(make_grid, grid_supervisor)
    ray.shutdown()  # the cluster goes away between two iterations
    with pytest.raises(CollectionError, match=r"lost the rollout workers.*--resume"):
        backend.rollouts(_grid_request())


def test_bad_ray_address_gets_a_clear_error(make_grid, grid_supervisor):
    if ray.is_initialized():
        ray.shutdown()
    with pytest.raises(
        ConnectionError, match=r"could not reach a Ray cluster at address='ray://127\.0\.0\.1:1'"
    ):
        _bc_once(
            make_grid,
            grid_supervisor,
            batch_size=1,
            backend=BackendConfig("ray", address="ray://127.0.0.1:1"),
        )


def test_a_started_backend_serves_several_runs_and_refuses_other_supervisors(
    make_grid, grid_supervisor, serial_run
):
    backend = ProcessBackend(workers=2)
    backend.start(make_grid, grid_supervisor)
    try:
        first = _run(make_grid, grid_supervisor, backend=backend)
        pids = backend.worker_pids()
        second = _run(make_grid, grid_supervisor, backend=backend)
        assert backend.worker_pids() == pids  # the same workers, not a new pool
        _same(serial_run, first)
        _same(serial_run, second)
        with pytest.raises(ValueError, match="started with another env factory or supervisor"):
            _run(make_grid, _raise_on_start_plus_one, backend=backend)
    finally:
        backend.close()


class CountedSVC(LinearSVC):
    """A LinearSVC that counts how often this process pickles it."""

    pickled: ClassVar[list[int]] = []

    def __getstate__(self):
        CountedSVC.pickled.append(1)
        return super().__getstate__()


def test_the_learner_goes_to_the_workers_once_per_fit(make_grid, grid_supervisor):
    CountedSVC.pickled.clear()
    # (tabulate=False: a table would travel instead of the learner)
    run = _run(
        make_grid,
        grid_supervisor,
        CountedSVC(),
        backend=BackendConfig("processes", 2),
        tabulate=False,
    )
    # Three fits; each learner is asked up to three times (evaluation, estimate, next
    # batch) on two workers, but pickled once: three times in all (clone() pickles not).
    assert len(CountedSVC.pickled) == len(run.history) == 3
    serial = _run(make_grid, grid_supervisor, CountedSVC(), tabulate=False)
    assert serial.history == run.history


@pytest.mark.skipif(not os.path.isdir("/dev/shm"), reason="makes a block by its file")
def test_a_block_made_but_never_sized_is_swept():
    """A worker stopped between creating its new block and sizing it leaves an empty one,
    which cannot be attached: the sweep still removes it, and the next one works."""
    from dartil.backends import shared

    transport = shared.Transport()
    try:
        spare = transport.delivery(0).spare
        os.close(os.open(f"/dev/shm/{spare}", os.O_CREAT | os.O_RDWR, 0o600))
        transport.sweep()
        assert spare not in _shared_blocks()
        transport.delivery(0)
        transport.sweep()  # (nothing left over from the last sweep)
    finally:
        transport.close()


@pytest.mark.slow
@pytest.mark.parametrize("workers", [2, 3])
def test_continuous_actions_are_identical_across_backends(workers):
    """A regressor's predictions do not change with how many rows it is asked with (the
    episodes a worker holds): every predict call has PREDICT_BLOCK rows."""
    from sklearn.linear_model import Ridge

    def controller(observations, envs):
        theta = np.arctan2(observations[:, 1], observations[:, 0])
        return np.clip(-10 * theta - 2 * observations[:, 2], -2, 2)[:, None]

    def run(backend):
        return dartil.train(
            "Pendulum-v1", controller, Ridge(), dartil.DART(), iterations=2, batch_size=3,
            eval_rollouts=3, backend=backend,
        )  # fmt: skip

    serial = run("serial")
    spread = run(BackendConfig("processes", workers))
    assert spread.history == serial.history
    np.testing.assert_array_equal(spread.data.actions, serial.data.actions)


def test_an_env_registered_only_in_the_driver_is_made_in_the_workers(tmp_path):
    """An env a --plugin module (or a script) registers is made in the workers by its
    spec, without that registration there."""
    (tmp_path / "registers.py").write_text(
        "import gymnasium as gym\n"
        "gym.register('registers/CP-v0', max_episode_steps=50,\n"
        "             entry_point='gymnasium.envs.classic_control.cartpole:CartPoleEnv')\n"
    )
    common = ["train", "--learner", "logistic", "--iterations", "1", "--batch-size", "2"]
    common += ["--eval-rollouts", "2", "--plugin", "registers", "--env", "registers/CP-v0"]
    common += ["--supervisor", "dartil_test_plugin:balance"]
    outputs = []
    for backend in (["--backend", "serial"], ["--backend", "processes", "--workers", "2"]):
        env = {**os.environ, "PYTHONPATH": f"{tmp_path}:{Path(__file__).parent / 'plugins'}"}
        result = subprocess.run(
            [str(Path(sys.executable).with_name("dartil")), *common, *backend,
             "--out", str(tmp_path / f"{backend[1]}.csv")],
            capture_output=True, text=True, timeout=300, env=env,
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
        outputs.append((tmp_path / f"{backend[1]}.csv").read_text())
    assert outputs[0] == outputs[1]


def test_a_started_backend_serves_two_runs_of_one_env_id():
    from dartil.learners import make_learner

    def balance(observations, envs):  # (a local function: it travels by value)
        return (observations[:, 2] + observations[:, 3] > 0).astype(np.int64)

    with ProcessBackend(2) as backend:
        runs = [
            dartil.train(
                "CartPole-v1",
                balance,
                make_learner("logistic"),
                dartil.DAgger(),
                iterations=1,
                batch_size=2,
                eval_rollouts=2,
                backend=backend,
            )
            for _ in range(2)
        ]
    assert runs[0].history == runs[1].history


def test_learner_directories_of_killed_drivers_are_removed_by_the_next_one(tmp_path, monkeypatch):
    """A SIGKILLed driver cannot remove its pickled learners (a CNN's is 100 MB): the
    next driver removes every directory whose lock nobody holds, never a live one's."""
    from dartil.backends.processes import learner_directory

    killed = subprocess.run(
        [sys.executable, "-c", "import os, signal\n"
         "from dartil.backends.processes import learner_directory\n"
         "print(learner_directory()[0], flush=True)\n"
         "os.kill(os.getpid(), signal.SIGKILL)"],
        capture_output=True, text=True, env={**os.environ, "TMPDIR": str(tmp_path)},
    )  # fmt: skip
    assert killed.returncode == -signal.SIGKILL
    abandoned = Path(killed.stdout.strip())
    assert abandoned.parent == tmp_path and (abandoned / "lock").exists()
    old = time.time() - 120
    os.utime(abandoned / "lock", (old, old))
    before_locks = tmp_path / "dartil-learner-old"  # (dartil before the lock: a day's wait)
    before_locks.mkdir()
    os.utime(before_locks, (old - 86_400, old - 86_400))
    recent = tmp_path / "dartil-learner-recent"  # (lock-less, or a driver starting up)
    recent.mkdir()
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    live, lock = learner_directory()
    os.utime(Path(live) / "lock", (old, old))
    try:
        assert not abandoned.exists() and not before_locks.exists() and recent.exists()
        _, second = learner_directory()  # (another driver's start: the live one stays)
        second.release()
        assert Path(live, "lock").exists()
    finally:
        lock.release()


def test_a_process_backend_holds_its_learner_directory_until_it_closes(make_grid):
    from dartil.files import lock_holder

    backend = make_backend("processes", 1)
    supervisor = dartil.TabularSupervisor.from_env(make_grid())
    learner = dartil.learners.fit_learner(LinearSVC(), np.zeros((2, 2)), np.array([0, 1]), 0)
    try:
        backend.start(make_grid, supervisor)
        request = RolloutRequest(
            episode_seeds(0, 1, Purpose.EVALUATE, 2), Behavior(beta=0.0), 10,
            gym.spaces.Discrete(5), learner=learner,
        )  # fmt: skip
        backend.rollouts(request)
        directory = Path(backend._learner_dir)
        assert lock_holder(directory / "lock")["pid"] == os.getpid()
    finally:
        backend.close()
    assert not directory.exists()


def test_a_lock_is_free_only_where_its_file_is_there_and_nobody_holds_it(tmp_path):
    from dartil.files import FileLock, lock_is_free

    path = tmp_path / "lock"
    assert not lock_is_free(path)  # (missing: nothing to tell)
    lock = FileLock(path)
    assert lock.acquire()
    assert not lock_is_free(path)  # held, by this process too
    lock.release()
    path.write_text("{}")  # what a killed holder leaves: the file, unlocked
    assert lock_is_free(path)


@pytest.mark.parametrize("method", [dartil.HGDAgger(lapse=0.2), dartil.SafeDAgger()])
def test_a_gated_method_gives_one_history_on_every_backend(
    local_ray, make_grid, grid_supervisor, method
):
    """The gated family's gates decide from each episode's own seed: serial, worker
    processes and Ray give the same history and data (issue 47)."""
    runs = [
        _run(make_grid, grid_supervisor, method=method, backend=BackendConfig(name, workers))
        for name, workers in (("serial", None), ("processes", 2), ("ray", 2))
    ]
    for other in runs[1:]:
        _same(runs[0], other)


@pytest.fixture
def pool_starts(monkeypatch):
    """Each ProcessBackend's start-ups and closes, counted."""
    counts = {"started": 0, "closed": 0}
    start, close = ProcessBackend._start, ProcessBackend.close

    def counted_start(self, factory, supervisor):
        counts["started"] += 1
        return start(self, factory, supervisor)

    def counted_close(self):
        counts["closed"] += self._pool is not None
        return close(self)

    monkeypatch.setattr(ProcessBackend, "_start", counted_start)
    monkeypatch.setattr(ProcessBackend, "close", counted_close)
    return counts


def test_a_comparisons_runs_on_one_setting_share_one_pool(pool_starts):
    """Every run of ``comparison`` (2 trials x 2 methods) uses one pool, started once and
    closed at the end; a Grid World comparison starts one per layout, one at a time; the
    rows are the serial ones."""
    from dartil.experiments.compare import comparison, gridworld_comparison
    from dartil.experiments.domains import DOMAINS

    methods = [dartil.BehaviorCloning(), dartil.DART(epsilon0=0.3)]
    small = dict(learner="linear-svc", iterations=1, batch_size=2, eval_rollouts=2)
    setting = DOMAINS["gridworld"].setting(0)
    pooled = comparison(setting, 2, methods, backend=BackendConfig("processes", 2), **small)
    assert pool_starts == {"started": 1, "closed": 1}
    serial = comparison(setting, 2, methods, **small)
    pd_testing = pytest.importorskip("pandas").testing
    pd_testing.assert_frame_equal(pooled, serial)
    gridworld_comparison([0, 1], methods, backend=BackendConfig("processes", 2), **small)
    assert pool_starts == {"started": 3, "closed": 3}


def test_a_figures_cells_of_one_environment_share_one_pool(tmp_path, pool_starts):
    """run_figure on the processes backend: one pool per environment (2 here), for all
    its cells, and the table the serial backend gives."""
    from tests.test_experiments import tiny_spec

    from dartil.experiments.runner import run_figure

    spec = tiny_spec(environments=2)
    pooled = run_figure(spec, tmp_path / "pooled", backend=BackendConfig("processes", 2))
    assert pool_starts == {"started": spec.environments, "closed": spec.environments}
    serial = run_figure(spec, tmp_path / "serial")
    pytest.importorskip("pandas").testing.assert_frame_equal(pooled, serial)


def test_a_ray_backend_is_made_per_run_and_a_serial_one_is_not_kept():
    """(Ray actors whose node died between runs would wait for ever for a restart.)"""
    from dartil.backends import BackendReuse

    setting = object()
    for name in ("serial", "ray"):
        config = BackendConfig(name, 1 if name == "serial" else 2)
        with BackendReuse(config) as reuse:
            assert reuse.backend(setting) is config
