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
