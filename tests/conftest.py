"""Shared fixtures: small Grid Worlds and their supervisors."""

from __future__ import annotations

import os
from functools import partial

import gymnasium as gym
import pytest

import dartil

# Ray starts its workers at nice 15, so they yield to every other process: beside the
# other pytest-xdist process (or anything else busy on these 2 cores) a Ray worker got
# about 1/30 of a core, and the Ray tests took 10 minutes. The tests run them at nice 0.
os.environ.setdefault("RAY_worker_niceness", "0")


@pytest.fixture(scope="session")
def make_grid():
    """A picklable factory for the Grid World of layout 1."""
    return partial(gym.make, "dartil/GridWorld-v0", layout_seed=1)


@pytest.fixture(scope="session")
def grid_supervisor(make_grid):
    return dartil.TabularSupervisor.from_env(make_grid())


@pytest.fixture
def plain_output():
    """The environment for a CLI whose output a test reads: this one, less what forces
    colour or terminal control codes onto a pipe (a copy: a test may add to it)."""
    return {k: v for k, v in os.environ.items() if k not in ("FORCE_COLOR", "TTY_COMPATIBLE")}


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``make test``: ``-n 2 --dist loadgroup``) the tests that start
    Ray run in one worker, one after another: two Rays at once on one machine contend for
    the client server's ports."""
    for item in items:
        if item.path.name in ("test_backends.py", "test_ray_cluster.py"):
            item.add_marker(pytest.mark.xdist_group("ray"))
