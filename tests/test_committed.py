"""The committed figures stay usable: each finished cell in ``docs/results`` is its
committed spec's (the header's digest), and the spec this dartil builds for that figure
is the committed one, so ``--resume`` keeps the cells rather than computing them again."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dartil.experiments.cells import spec_digest
from dartil.experiments.specs import FigureSpec, figure_spec

RESULTS = Path(__file__).resolve().parent.parent / "docs" / "results"
#: The committed figures dartil builds itself: directory -> (figure, scale, protocol).
BUILT = {
    "interactive-gridworld": ("interactive-gridworld", "paper", "paper"),
    "interactive-gridworld-thrifty": ("interactive-gridworld-thrifty", "paper", "paper"),
    "interactive-hopper": ("interactive-hopper", "paper", "authors"),
    "interactive-hopper-thrifty": ("interactive-hopper-thrifty", "paper", "authors"),
    "interactive-lunar": ("interactive-lunar", "paper", "paper"),
    "interactive-lunar-thrifty": ("interactive-lunar-thrifty", "paper", "paper"),
    "mujoco": ("mujoco", "paper", "paper"),
    "mujoco-authors": ("mujoco", "paper", "authors"),
    "mujoco-caps": ("mujoco-caps", "paper", "authors"),
    "mujoco-caps-walker2d": ("mujoco-caps-walker2d", "paper", "authors"),
    "mujoco-random": ("mujoco-random", "paper", "paper"),
    "mujoco-random-authors": ("mujoco-random", "paper", "authors"),
}
#: Those run from a spec file of their own (``dartil reproduce FILE``).
FROM_FILE = {
    "fig4-300": "fig4-300-spec.json",
    "fig4-300-authors": "fig4-300-authors-spec.json",
    "fig4-300-authors-direct": "fig4-300-authors-direct-spec.json",
    "fig4-convolution": "fig4-convolution-spec.json",
    "fig4-first-learner": "fig4-first-learner-spec.json",
}


def _committed_spec(directory: str) -> dict:
    path = RESULTS / FROM_FILE.get(directory, f"{directory}/spec.json")
    return json.loads(path.read_text())


def _header_digests(directory: str) -> set[str]:
    cells = sorted((RESULTS / directory / "cells").glob("*.csv"))
    assert cells, directory
    return {json.loads(c.read_text().splitlines()[0].split(" ", 2)[2])["spec"] for c in cells}


def test_every_committed_figure_is_named_here():
    found = {d.name for d in RESULTS.iterdir() if (d / "cells").is_dir()}
    assert found == set(BUILT) | set(FROM_FILE)


@pytest.mark.parametrize("directory", sorted(set(BUILT) | set(FROM_FILE)))
def test_a_committed_figures_cells_are_its_specs(directory):
    committed = spec_digest(FigureSpec.from_dict(_committed_spec(directory)))
    assert _header_digests(directory) == {committed}


@pytest.mark.parametrize("directory", sorted(BUILT))
def test_this_dartil_builds_the_committed_spec(directory):
    name, scale, protocol = BUILT[directory]
    built = figure_spec(name, scale, protocol)
    assert spec_digest(built) == spec_digest(FigureSpec.from_dict(_committed_spec(directory)))
