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
