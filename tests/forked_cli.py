"""Runs of the real ``dartil`` command, each in a process of its own, without paying for
its imports every time.

A ``dartil`` process spends most of a tiny run importing (dartil, scikit-learn and
SciPy, pandas, matplotlib: about 1.6 s of the 1.9 s of a one-iteration ``train`` on the
2-core EPYC the suite runs on), and the suite starts the command well over a hundred
times. :func:`run_cli` has one server process per test process import all of that once;
each run is a child forked from it, which sets up its working directory, environment,
standard streams and ``sys.argv`` as a fresh ``dartil`` process would have them and then
calls ``dartil.cli.main`` and exits the way the interpreter does (non-daemon threads
joined, ``atexit`` handlers run). So a run is still a separate process, with its own
exit status, signals, files and children; what differs from the console script is only
that the modules are already imported.

Where that difference could matter, the run goes to a real ``subprocess.run`` instead:
an environment whose ``PYTHON*`` variables differ from the server's (they act at the
interpreter's start), or a platform without ``os.fork``. Tests that signal the command,
read it while it runs or time its start use ``subprocess`` directly.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

DARTIL = str(Path(sys.executable).with_name("dartil"))

# What the server imports before it forks any run: what every run would import itself.
_PRELOAD = (
    "dartil.cli",
    "dartil.experiments.runner",
    "dartil.backends.processes",
    "sklearn.svm",
    "pandas",
    "matplotlib.pyplot",
)

_SERVER = r"""
sys.path[0] = os.path.dirname(DARTIL)  # where the console script's own path starts
import matplotlib
matplotlib.use("Agg")
for name in PRELOAD:
    importlib.import_module(name)
requests, replies = os.fdopen(0, "r"), os.fdopen(1, "w", buffering=1)
for line in requests:
    request = json.loads(line)
    pid = os.fork()
    if pid == 0:
        run(request)  # never returns
    replies.write(json.dumps({"pid": pid}) + "\n")
    _, status = os.waitpid(pid, 0)
    replies.write(json.dumps({"status": os.waitstatus_to_exitcode(status)}) + "\n")
"""

_CHILD = r"""
def run(request):
    import atexit, threading, traceback
    code = 1
    try:
        os.chdir(request["cwd"])
        os.environ.clear()
        os.environ.update(request["env"])
        stdin = os.open(request["stdin"], os.O_RDONLY)
        stdout = os.open(request["stdout"], os.O_WRONLY)
        stderr = os.open(request["stderr"], os.O_WRONLY)
        for source, target in ((stdin, 0), (stdout, 1), (stderr, 2)):
            os.dup2(source, target)
            os.close(source)
        sys.stdin = open(0, "r", closefd=False)
        sys.stdout = open(1, "w", closefd=False)
        sys.stderr = open(2, "w", closefd=False, buffering=1)
        sys.argv = [DARTIL, *request["args"]]
        from dartil.cli import main
        try:
            code = main()
        except SystemExit as exit:
            code = exit.code
        if code is None:
            code = 0
        elif not isinstance(code, int):
            print(code, file=sys.stderr)
            code = 1
        threading._shutdown()
        atexit._run_exitfuncs()
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:
                pass
        os._exit(code)
"""


class _Server:
    def __init__(self) -> None:
        source = (
            f"import importlib, json, os, sys\nDARTIL = {DARTIL!r}\nPRELOAD = {_PRELOAD!r}\n"
            + _CHILD
            + _SERVER
        )
        self.process = subprocess.Popen(
            [sys.executable, "-c", source],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self.environment = dict(os.environ)

    def alive(self) -> bool:
        return self.process.poll() is None

    def reply(self, timeout: float | None) -> dict:
        ready, _, _ = select.select([self.process.stdout], [], [], timeout)
        if not ready:
            raise TimeoutError
        line = self.process.stdout.readline()
        if not line:
            raise ConnectionError("the CLI server ended")
        return json.loads(line)

    def close(self) -> None:
        self.process.kill()
        self.process.wait()


_server: _Server | None = None


def _forkable(env: dict[str, str]) -> bool:
    if not hasattr(os, "fork"):
        return False
    server = _server.environment if _server is not None else os.environ
    names = {k for k in (*env, *server) if k.startswith("PYTHON")}
    return all(env.get(k) == server.get(k) for k in names)


def run_cli(
    command: list,
    *,
    cwd: str | os.PathLike | None = None,
    env: dict[str, str] | None = None,
    timeout: float | None = None,
    input: str | None = None,
    check: bool = False,
) -> subprocess.CompletedProcess:
    """``subprocess.run(command, capture_output=True, text=True, ...)`` for a ``command``
    of :data:`DARTIL` and its arguments, in a process forked from the server (see the
    module docs)."""
    global _server
    if not command or command[0] != DARTIL:
        raise ValueError(f"run_cli runs the dartil command, not {command!r}")
    env = dict(os.environ if env is None else env)
    args = [str(arg) for arg in command[1:]]
    if not _forkable(env):
        return subprocess.run(
            [DARTIL, *args], capture_output=True, text=True, cwd=cwd, env=env,
            timeout=timeout, input=input, check=check,
        )  # fmt: skip
    if _server is None or not _server.alive():
        _server = _Server()
    with tempfile.TemporaryDirectory(prefix="dartil-cli-") as scratch:
        streams = {name: Path(scratch, name) for name in ("stdin", "stdout", "stderr")}
        streams["stdin"].write_text(input or "")
        for name in ("stdout", "stderr"):
            streams[name].touch()
        request = {
            "args": args,
            "cwd": str(Path(cwd if cwd is not None else os.getcwd()).resolve()),
            "env": env,
            **{name: str(path) for name, path in streams.items()},
        }
        _server.process.stdin.write(json.dumps(request) + "\n")
        _server.process.stdin.flush()
        pid = _server.reply(30)["pid"]
        try:
            status = _server.reply(timeout)["status"]
        except TimeoutError:
            os.kill(pid, signal.SIGKILL)
            _server.reply(30)
            raise subprocess.TimeoutExpired(
                [DARTIL, *args],
                timeout,
                streams["stdout"].read_text(),
                streams["stderr"].read_text(),
            ) from None
        result = subprocess.CompletedProcess(
            [DARTIL, *args], status, streams["stdout"].read_text(), streams["stderr"].read_text()
        )
    if check:
        result.check_returncode()
    return result
