"""A real local Ray cluster (``ray start --head`` on loopback), joined with
``address="auto"`` and with a ``ray://`` client address: the history is the serial one."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("ray")

RAY = str(Path(sys.executable).with_name("ray"))
#: What Ray's client server says when it fails its own start (not dartil's doing).
RAY_START_FAILURES = ("Starting Ray client server failed", "Initialization failure from server")

SCRIPT = """
import sys
from functools import partial
import gymnasium as gym
from sklearn.svm import LinearSVC
import dartil

def run(backend):
    make = partial(gym.make, "dartil/GridWorld-v0", layout_seed=1)
    supervisor = dartil.TabularSupervisor.from_env(make())
    return dartil.train(make, supervisor, LinearSVC(), dartil.DART(0.5, estimation_rollouts=2),
                        iterations=2, batch_size=4, eval_rollouts=3, backend=backend).history

if __name__ == "__main__":
    clustered = run(dartil.BackendConfig("ray", workers=2, address=sys.argv[1]))
    print("same" if clustered == run("serial") else "different")
"""


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.slow
def test_a_local_ray_cluster_gives_the_serial_history(tmp_path):
    port, client_port = _free_port(), _free_port()
    environment = {**os.environ, "RAY_ADDRESS": f"127.0.0.1:{port}"}
    start = [RAY, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}"]
    start += [f"--ray-client-server-port={client_port}", "--num-cpus=2"]
    start += ["--include-dashboard=false", "--disable-usage-stats"]
    script = tmp_path / "join.py"
    script.write_text(SCRIPT)
    try:
        started = subprocess.run(start, capture_output=True, text=True, timeout=180)
        assert started.returncode == 0, started.stderr
        for address in ("auto", f"ray://127.0.0.1:{client_port}"):
            # Ray's client server sometimes fails its own start (on a slow machine its
            # per-client server can die starting: "Initialization failure from server").
            for _ in range(3):
                joined = subprocess.run(
                    [sys.executable, str(script), address],
                    capture_output=True,
                    text=True,
                    timeout=300,
                    env=environment,
                    cwd=tmp_path,
                )
                if not any(failed in joined.stderr for failed in RAY_START_FAILURES):
                    break
            assert joined.returncode == 0, joined.stderr[-3000:]
            assert joined.stdout.strip().splitlines()[-1] == "same", address
    finally:
        subprocess.run([RAY, "stop", "--force"], capture_output=True, timeout=120, env=environment)


LOCAL = """
import sys
from functools import partial
import gymnasium as gym
from sklearn.svm import LinearSVC
import dartil

make = partial(gym.make, "dartil/GridWorld-v0", layout_seed=1)
supervisor = dartil.TabularSupervisor.from_env(make())

def run(backend):
    return dartil.train(make, supervisor, LinearSVC(), dartil.DART(0.5, estimation_rollouts=2),
                        iterations=2, batch_size=4, eval_rollouts=3, backend=backend).history

clustered = run(dartil.BackendConfig("ray", workers=2))
import ray
nodes = ray.nodes()
print("same" if clustered == run("serial") else "different", len(nodes))
"""


@pytest.fixture
def ray_tmp():
    """A short Ray temp directory of the test's own (Ray's socket paths must stay under
    108 bytes, which pytest's tmp_path can exceed)."""
    import shutil
    import tempfile

    directory = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
    yield directory
    shutil.rmtree(directory, ignore_errors=True)


def _run_local(tmp_path, environment) -> str:
    script = tmp_path / "local.py"
    script.write_text(LOCAL)
    done = subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        timeout=300,
        env=environment,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout.strip().splitlines()[-1]


@pytest.mark.slow
def test_address_none_starts_its_own_ray_beside_a_running_cluster(tmp_path, ray_tmp):
    # A cluster on loopback, with its current-cluster file in this test's own Ray temp
    # directory (RAY_TMPDIR): address=None must not join it (nor refuse num_cpus).
    port = _free_port()
    environment = {**os.environ, "RAY_TMPDIR": str(ray_tmp)}
    environment.pop("RAY_ADDRESS", None)
    start = [RAY, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}"]
    start += ["--num-cpus=1", "--include-dashboard=false", "--disable-usage-stats"]
    start += [f"--ray-client-server-port={_free_port()}"]
    try:
        started = subprocess.run(
            start, capture_output=True, text=True, timeout=180, env=environment
        )
        assert started.returncode == 0, started.stderr
        assert (ray_tmp / "ray" / "ray_current_cluster").is_file()
        assert _run_local(tmp_path, environment) == "same 1"  # one node: its own
    finally:
        subprocess.run([RAY, "stop", "--force"], capture_output=True, timeout=120, env=environment)


@pytest.mark.slow
def test_address_none_starts_its_own_ray_despite_a_stale_cluster_file(tmp_path, ray_tmp):
    stale = ray_tmp / "ray" / "ray_current_cluster"
    stale.parent.mkdir(parents=True)
    stale.write_text(f"127.0.0.1:{_free_port()}")  # a killed cluster's: nothing listens
    environment = {**os.environ, "RAY_TMPDIR": str(ray_tmp)}
    environment.pop("RAY_ADDRESS", None)
    assert _run_local(tmp_path, environment) == "same 1"


def test_an_unreachable_cluster_is_named_with_where_its_address_came_from(monkeypatch, tmp_path):
    from dartil.backends.ray import _described

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("RAY_TMPDIR", str(tmp_path))
    assert "no cluster to join" in _described("auto")
    (tmp_path / "ray").mkdir()
    (tmp_path / "ray" / "ray_current_cluster").write_text("127.0.0.1:6390")
    assert "'127.0.0.1:6390' from Ray's current-cluster file" in _described("auto")
    monkeypatch.setenv("RAY_ADDRESS", "10.1.2.3:6379")
    assert _described("auto") == "address='auto', which is RAY_ADDRESS='10.1.2.3:6379'"
    assert _described("ray://h:1") == "address='ray://h:1' (the argument)"
    assert _described(None) == "address=None (a new local Ray)"


# -- nodes lost and joining: a two-node cluster in a network namespace of its own ---------
NODES = Path(__file__).with_name("ray_nodes.py")


def _own_network() -> bool:
    """Whether this machine lets a user make a network namespace (``unshare -rn``): in
    one, loopback is the only interface, so Ray's GCS and raylets, which bind every
    interface whatever ``--node-ip-address`` says, listen on loopback alone."""
    try:
        done = subprocess.run(
            ["unshare", "-rn", "ip", "link", "set", "lo", "up"], capture_output=True, timeout=30
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


def _scenario(name: str, ray_tmp: Path, *args: str) -> dict:
    import json

    if not _own_network():
        pytest.skip("needs a network namespace (unshare -rn) to keep Ray's sockets on loopback")
    done = subprocess.run(
        ["unshare", "-rn", sys.executable, str(NODES), name, str(ray_tmp), *args],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=ray_tmp,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    found = json.loads([line for line in done.stdout.splitlines() if line.startswith("{")][-1])
    assert found.pop("links") == ["lo"]  # nothing but loopback to listen on
    return found


@pytest.mark.slow
def test_a_node_lost_mid_run_leaves_the_serial_history(ray_tmp):
    # Two actors, one on each node; the second node's raylet is SIGKILLed mid-collection:
    # its chunks go to the actor left, and the run ends as a serial one does.
    found = _scenario("node-lost", ray_tmp)
    assert found["mid_run"], found
    assert found["same"] and found["workers_after"] == 1, found


@pytest.mark.slow
def test_a_node_joining_mid_run_gets_actors_and_the_serial_history(ray_tmp):
    found = _scenario("node-joins", ray_tmp)
    assert found["mid_run"], found
    assert found["same"] and found["workers_after"] == 2, found


@pytest.mark.slow
def test_every_node_lost_stops_with_one_line_and_resume_finishes(ray_tmp):
    found = _scenario("every-node-lost", ray_tmp, str(ray_tmp))
    assert found["first_rc"] == 2, found
    last = found["first_stderr"].strip().splitlines()[-1]
    assert last.startswith("dartil: error: the Ray cluster lost every rollout worker"), last
    assert "the actor on 127.0.0.3" in last and "--resume" in last, last
    assert "Traceback" not in found["first_stderr"]
    assert 1 <= found["cells_before_resume"] < 4, found
    assert found["resumed_rc"] == 0, found["resumed_stderr"]
    assert found["same_table"], found  # the resumed table is the serial run's


def test_a_lost_actor_is_named_by_its_node_and_cause():
    from dartil.backends.ray import _why_lost

    node = RuntimeError(
        "The actor died unexpectedly before finishing this task.\n\tclass_name: _RayWorker\n"
        "\tactor_id: 2be8\n\tip: 127.0.0.3\nThe actor died because its node has died. Node "
        "Id: caa6\n\tthe actor's node was terminated unexpectedly"
    )
    assert _why_lost(node) == "the actor on 127.0.0.3: its node has died"
    process = RuntimeError(
        "The actor died unexpectedly before finishing this task.\n\tclass_name: A\n\tpid: 21\n"
        "\tip: 10.0.0.5\nThe actor is dead because its worker process has died. Worker exit"
    )
    assert _why_lost(process) == "the actor on 10.0.0.5 (pid 21): its worker process has died"
    assert _why_lost(ValueError("first\nsecond")) == "ValueError: first"
