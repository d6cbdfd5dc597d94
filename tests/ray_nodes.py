"""A two-node Ray cluster on loopback for the node-fault tests (tests/test_ray_cluster.py).

Run as a script inside a network namespace of its own (``unshare -rn``), where loopback is
the only interface, so every socket Ray opens (its GCS and raylets bind all interfaces)
stays on it. ``python ray_nodes.py SCENARIO RAY_TMPDIR`` prints one JSON line of what
happened. The head is 127.0.0.2, a second node 127.0.0.3 (``ray start --address``); the
raylet killed is found by its node address and this run's temp directory.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
from functools import partial
from pathlib import Path

HEAD, SECOND, THIRD = "127.0.0.2", "127.0.0.3", "127.0.0.4"
PORT = 6379
RAY = str(Path(sys.executable).with_name("ray"))
DARTIL = str(Path(sys.executable).with_name("dartil"))


def environment(temp: str) -> dict:
    # A killed raylet refuses the GCS's checks at once: declared dead after 5 checks 1 s
    # apart (Ray's default: 3 s apart). A live one, slow on a loaded machine, has 5 s to
    # answer each, as by default.
    return {
        **os.environ,
        "RAY_TMPDIR": temp,
        "RAY_health_check_period_ms": "1000",
        "RAY_health_check_failure_threshold": "5",
        "RAY_ADDRESS": f"{HEAD}:{PORT}",
    }


def start_node(temp: str, ip: str, cpus: int, head: bool = False) -> None:
    command = [RAY, "start", f"--node-ip-address={ip}", f"--num-cpus={cpus}"]
    command += ["--disable-usage-stats"]
    if head:
        command += ["--head", f"--port={PORT}", "--include-dashboard=false"]
    else:
        command += [f"--address={HEAD}:{PORT}"]
    done = subprocess.run(command, capture_output=True, text=True, env=environment(temp))
    if done.returncode != 0:
        raise RuntimeError(f"ray start failed: {done.stderr[-2000:]}")


def raylet_of(ip: str, temp: str) -> int:
    """The pid of the raylet of node ``ip`` in this run's temp directory."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        text = b" ".join(argv).decode(errors="replace")
        if argv and argv[0].endswith(b"/raylet") and f"={ip}" in text and temp in text:
            return int(entry.name)
    raise RuntimeError(f"no raylet for node {ip} under {temp}")


class SlowSupervisor:
    """The Grid World's supervisor, 10 ms a call: collection lasts long enough for a fault
    to land in the middle of it."""

    def __init__(self, inner) -> None:
        self.inner = inner

    def act(self, observations, envs):
        time.sleep(0.01)
        return self.inner.act(observations, envs)

    def expected_return(self, horizon):
        return self.inner.expected_return(horizon)


def train(backend):
    import gymnasium as gym
    from sklearn.svm import LinearSVC

    import dartil

    make = partial(gym.make, "dartil/GridWorld-v0", layout_seed=1)
    supervisor = SlowSupervisor(dartil.TabularSupervisor.from_env(make()))
    method = dartil.DART(0.5, estimation_rollouts=2)
    return dartil.train(
        make, supervisor, LinearSVC(), method, iterations=3, batch_size=8, eval_rollouts=4,
        backend=backend,
    )  # fmt: skip


def after(seconds: float, action) -> threading.Thread:
    def run():
        time.sleep(seconds)
        action()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def run_with_fault(backend, seconds: float, fault) -> dict:
    """Train on ``backend`` with ``fault()`` ``seconds`` into the run, then serially."""
    struck = []
    began = time.monotonic()
    striker = after(seconds, lambda: (fault(), struck.append(time.monotonic())))
    clustered = train(backend)
    ended = time.monotonic()
    striker.join()
    workers = backend.workers
    backend.close()
    return {
        "same": clustered.history == train("serial").history,
        "mid_run": bool(struck) and began < struck[0] < ended,
        "workers_after": workers,
        "seconds": round(ended - began, 1),
    }


def node_lost(temp: str) -> dict:
    """Two actors, one a node; the second node's raylet is killed mid-collection."""
    from dartil.backends import RayBackend

    start_node(temp, HEAD, 1, head=True)
    start_node(temp, SECOND, 1)
    victim = raylet_of(SECOND, temp)
    backend = RayBackend(workers=2, address=f"{HEAD}:{PORT}")
    return run_with_fault(backend, 4.0, lambda: os.kill(victim, signal.SIGKILL))


def node_joins(temp: str) -> dict:
    """One node of one CPU (so one actor); a second node joins mid-run."""
    from dartil.backends import RayBackend

    start_node(temp, HEAD, 1, head=True)
    backend = RayBackend(address=f"{HEAD}:{PORT}")  # workers: the cluster's CPUs
    return run_with_fault(backend, 3.0, lambda: start_node(temp, SECOND, 1))


def small_spec(path: Path) -> Path:
    """Fig. 1's first panel at quick scale, two lines on two layouts: four cells."""
    import dataclasses

    from dartil.experiments.specs import figure_spec

    spec = figure_spec("fig1", "quick")
    panel = spec.panels[0]
    panel = dataclasses.replace(panel, methods=(panel.methods[0], panel.methods[-1]))
    spec = dataclasses.replace(spec, name="faults", panels=(panel,), environments=2)
    path.write_text(json.dumps(spec.to_dict()))
    return path


def reproduce(spec: Path, out: str, temp: str, *extra: str) -> subprocess.Popen:
    command = [DARTIL, "reproduce", str(spec), "--out", out, *extra]
    env = {**environment(temp), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )


def every_node_lost(temp: str, out: str) -> dict:
    """A head without CPUs and one node holding every actor: the node's raylet is killed
    once the first cell is done; the run stops with one line, and after a new node
    joins, ``--resume`` finishes it with the serial run's table."""
    spec = small_spec(Path(out) / "faults.json")
    on_ray = ("--backend", "ray", "--address", f"{HEAD}:{PORT}", "--workers", "2")
    start_node(temp, HEAD, 0, head=True)
    start_node(temp, SECOND, 2)
    victim = raylet_of(SECOND, temp)
    running = reproduce(spec, f"{out}/ray", temp, *on_ray)
    cells = Path(out) / "ray" / "faults" / "cells"
    deadline = time.monotonic() + 300
    while not (cells.is_dir() and any(cells.glob("*.csv"))) and time.monotonic() < deadline:
        time.sleep(0.1)
    os.kill(victim, signal.SIGKILL)
    _, stderr = running.communicate(timeout=300)
    finished_before = len(list(cells.glob("*.csv")))
    start_node(temp, THIRD, 2)
    resumed = reproduce(spec, f"{out}/ray", temp, *on_ray, "--resume")
    _, resumed_err = resumed.communicate(timeout=600)
    serial = reproduce(spec, f"{out}/serial", temp)
    serial.communicate(timeout=600)
    tables = [Path(out, run, "faults", "results.csv") for run in ("ray", "serial")]
    return {
        "first_rc": running.returncode,
        "first_stderr": stderr,
        "cells_before_resume": finished_before,
        "resumed_rc": resumed.returncode,
        "resumed_stderr": resumed_err[-2000:],
        "same_table": all(t.is_file() for t in tables)
        and tables[0].read_bytes() == tables[1].read_bytes(),
    }


if __name__ == "__main__":
    scenario, temp = sys.argv[1], sys.argv[2]
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    try:
        if scenario == "every-node-lost":
            found = every_node_lost(temp, sys.argv[3])
        else:
            found = {"node-lost": node_lost, "node-joins": node_joins}[scenario](temp)
        links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
        found["links"] = [line.split(":")[1].strip() for line in links.splitlines()]
        print(json.dumps(found), flush=True)
    except BaseException:
        traceback.print_exc()  # (now: once Ray stops, its core worker ends this process)
        sys.stderr.flush()
        raise
    finally:
        import ray

        ray.shutdown()
        subprocess.run([RAY, "stop", "--force"], capture_output=True, env=environment(temp))
