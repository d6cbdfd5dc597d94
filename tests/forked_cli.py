"""Runs of the real ``dartil`` command, each in a process of its own, without paying for
its imports every time.

A ``dartil`` process spends most of a tiny run importing (dartil, scikit-learn and
SciPy, pandas, matplotlib: about 1.6 s of the 1.9 s of a one-iteration ``train`` on the
2-core EPYC the suite runs on), and the suite starts the command well over a hundred
times. :func:`run_cli` has one server process per test process import all of that once;
each run is a child forked from it, which sets up its working directory, environment,
standard streams and ``sys.argv`` as a fresh ``dartil`` process would have them, reseeds
what a fork would otherwise share (numpy's global generator; Python's ``random`` reseeds
itself), runs the console script's ``sys.exit(main())`` and ends as the interpreter's
shutdown would (non-daemon threads joined, ``atexit`` handlers run, the streams
flushed), but without tearing the preloaded modules down (half a second a run). Its
output comes back through named pipes read to their end, as ``subprocess.run`` reads its
pipes: a run whose worker or forkserver outlives it and keeps them open makes the call
wait (and time out), not pass.

What differs from the console script: the modules are already imported, so settings
read at import time are the server's. The server starts from the environment the test
process had when this module was imported, in ``/``; a run whose environment differs
from it in a variable read at start or import (``PYTHON*``, the BLAS and OpenMP thread
counts, the locale, matplotlib's settings, ``HOME``, ``TZ``) goes to a real
``subprocess.run`` instead, as it does where there is no ``os.fork``. String hashing uses
the server's seed in every run (a fresh process draws its own). Tests that signal the
command, read it while it runs or time its start use ``subprocess`` directly.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import locale
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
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

#: The environment the server starts from (this process's, before any test changes it).
_ENVIRONMENT = dict(os.environ)
#: Variables that act when the interpreter starts or a preloaded module is imported...
_AT_START = ("PYTHON", "OMP_", "OPENBLAS_", "MKL_", "MPL", "LANG", "LC_", "HOME", "TZ")
#: ... but for these, read when used (Ray's driver sets PYTHONBREAKPOINT in its process).
_WHEN_USED = ("PYTHONBREAKPOINT",)

_SERVER = r"""
import importlib, json, os, sys
sys.path[0] = os.path.dirname(DARTIL)  # where the console script's own path starts
import matplotlib
matplotlib.use("Agg")
for name in PRELOAD:
    importlib.import_module(name)


def run(request):
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    for path, target, flags in (
        (request["stdin"], 0, os.O_RDONLY),
        (request["stdout"], 1, os.O_WRONLY),
        (request["stderr"], 2, os.O_WRONLY),
    ):
        opened = os.open(path, flags)
        os.dup2(opened, target)
        os.close(opened)
    # sys.stdin, stdout and stderr are the interpreter's own, on these descriptors now
    # (never written by the server: nothing of its own is buffered in them).
    import numpy
    numpy.random.seed()  # (what a fresh process's global generator would be: unseeded)
    sys.argv = [DARTIL, *request["args"]]
    from dartil.cli import main
    code = finish(main)
    # The interpreter's shutdown as it matters to a run (threads, atexit, the streams'
    # last flush), less the teardown of the preloaded modules (half a second a run).
    import atexit, threading
    threading._shutdown()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:
            code = 120  # (what Python exits with when its last flush fails)
    os._exit(code)


def finish(main):
    # The console script's sys.exit(main()), as the exit code Python would give.
    import traceback
    try:
        code = main()
    except SystemExit as exit:
        code = exit.code
    except KeyboardInterrupt:
        traceback.print_exc()
        return 130
    except BaseException:
        traceback.print_exc()
        return 1
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    print(code, file=sys.stderr)
    return 1


requests = open(0, "r", closefd=False)
replies = open(1, "w", buffering=1, closefd=False)
for line in requests:
    request = json.loads(line)
    pid = os.fork()
    if pid == 0:
        run(request)
    replies.write(json.dumps({"id": request["id"], "pid": pid}) + "\n")
    _, status = os.waitpid(pid, 0)
    code = os.waitstatus_to_exitcode(status)
    replies.write(json.dumps({"id": request["id"], "status": code}) + "\n")
"""


class _Server:
    def __init__(self) -> None:
        source = f"DARTIL = {DARTIL!r}\nPRELOAD = {_PRELOAD!r}\n" + _SERVER
        self.process = subprocess.Popen(
            [sys.executable, "-c", source],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=_ENVIRONMENT,
            cwd="/",
        )
        self.pending = b""

    def alive(self) -> bool:
        return self.process.poll() is None

    def send(self, request: dict) -> None:
        self.process.stdin.write(json.dumps(request).encode() + b"\n")
        self.process.stdin.flush()

    def receive(self) -> bool:
        """Read what the server has sent (False: it ended)."""
        chunk = os.read(self.process.stdout.fileno(), 65536)
        self.pending += chunk
        return bool(chunk)

    def replies_for(self, request_id: int):
        """The complete replies received so far to ``request_id`` (others are dropped:
        an earlier run's)."""
        while True:
            line, newline, rest = self.pending.partition(b"\n")
            if not newline:
                return
            self.pending = rest
            reply = json.loads(line)
            if reply["id"] == request_id:
                yield reply

    def close(self) -> None:
        self.process.kill()
        self.process.wait()


_server: _Server | None = None
_ids = itertools.count()


def start_differences(env: dict[str, str]) -> set[str]:
    """The variables that act at start or import on which ``env`` differs from the
    server's environment (any: the run gets a fresh process)."""
    names = {k for k in (*env, *_ENVIRONMENT) if k.startswith(_AT_START)} - set(_WHEN_USED)
    return {k for k in names if env.get(k) != _ENVIRONMENT.get(k)}


def _forkable(env: dict[str, str]) -> bool:
    return hasattr(os, "fork") and not start_differences(env)


def run_cli(
    command: list,
    *,
    cwd: str | os.PathLike | None = None,
    env: dict[str, str] | None = None,
    timeout: float | None = None,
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
            timeout=timeout, check=check,
        )  # fmt: skip
    directory = Path(cwd if cwd is not None else os.getcwd()).resolve()
    if not directory.is_dir():  # (as subprocess.run raises for a missing cwd)
        raise FileNotFoundError(f"no such directory: {str(directory)!r}")
    if _server is None or not _server.alive():
        _server = _Server()
    try:
        returncode, stdout, stderr = _run(_server, args, directory, env, timeout)
    except BaseException:
        # Whatever went wrong (a timeout, Ctrl-C), the server's replies are out of step
        # with this caller: a fresh server for the next run.
        _server.close()
        _server = None
        raise
    result = subprocess.CompletedProcess([DARTIL, *args], returncode, stdout, stderr)
    if check:
        result.check_returncode()
    return result


def _run(server: _Server, args, directory: Path, env, timeout) -> tuple[int, str, str]:
    deadline = None if timeout is None else time.monotonic() + timeout
    with tempfile.TemporaryDirectory(prefix="dartil-cli-") as scratch:
        stdin = Path(scratch, "stdin")
        stdin.write_text("")
        pipes = {name: Path(scratch, name) for name in ("stdout", "stderr")}
        readers, writers, output = {}, [], {}
        for name, path in pipes.items():
            os.mkfifo(path)
            readers[os.open(path, os.O_RDONLY | os.O_NONBLOCK)] = name
            # Held until the run's status is in, so that the pipes read as ended only
            # once the run and everything it started have closed them.
            writers.append(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
            output[name] = []
        request_id = next(_ids)
        request = {"id": request_id, "args": args, "cwd": str(directory), "env": env}
        server.send({**request, "stdin": str(stdin), **{n: str(p) for n, p in pipes.items()}})
        pid, status, replies = None, None, server.process.stdout.fileno()
        try:
            while readers:
                waiting = [*readers, *([replies] if status is None else [])]
                left = None if deadline is None else deadline - time.monotonic()
                ready = select.select(waiting, [], [], left)[0] if left is None or left > 0 else []
                if not ready:
                    if pid is not None:
                        with contextlib.suppress(ProcessLookupError):  # (ended meanwhile)
                            os.kill(pid, signal.SIGKILL)
                        _reaped(server, request_id, replies)
                    text = [_text(output[n]) for n in ("stdout", "stderr")]
                    raise subprocess.TimeoutExpired([DARTIL, *args], timeout, *text)
                for fd in ready:
                    if fd == replies:
                        if not server.receive():
                            raise ConnectionError("the CLI server ended")
                        for reply in server.replies_for(request_id):
                            pid = reply.get("pid", pid)
                            if "status" in reply:
                                status = reply["status"]
                                for writer in writers:
                                    os.close(writer)
                                writers.clear()
                        continue
                    chunk = os.read(fd, 65536)
                    if chunk:
                        output[readers[fd]].append(chunk)
                    else:
                        os.close(fd)
                        del readers[fd]
        finally:
            for fd in [*readers, *writers]:
                os.close(fd)
    return status, _text(output["stdout"]), _text(output["stderr"])


def _reaped(server: _Server, request_id: int, replies: int, wait: float = 10.0) -> None:
    """Wait (up to ``wait`` seconds) for the server to report the killed run's status:
    then it has reaped the run, which leaves no zombie behind."""
    deadline = time.monotonic() + wait
    while not any("status" in reply for reply in server.replies_for(request_id)):
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([replies], [], [], left)[0] or not server.receive():
            return


def _text(chunks: list[bytes]) -> str:
    """What ``subprocess.run(..., text=True)`` makes of the bytes: the locale's decoding
    and universal newlines."""
    data = b"".join(chunks).decode(locale.getpreferredencoding(False))
    return data.replace("\r\n", "\n").replace("\r", "\n")
