"""Shared fixtures: small Grid Worlds and their supervisors."""

from __future__ import annotations

from functools import partial

import gymnasium as gym
import pytest

import dartil


@pytest.fixture(scope="session")
def make_grid():
    """A picklable factory for the Grid World of layout 1."""
    return partial(gym.make, "dartil/GridWorld-v0", layout_seed=1)


@pytest.fixture(scope="session")
def grid_supervisor(make_grid):
    return dartil.TabularSupervisor.from_env(make_grid())


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``make test``: ``-n 2 --dist loadgroup``) the tests that start
    Ray run in one worker, one after another: two Rays at once on one machine contend for
    the client server's ports."""
    for item in items:
        if item.path.name in ("test_backends.py", "test_ray_cluster.py"):
            item.add_marker(pytest.mark.xdist_group("ray"))
