"""DART's estimate as named parts (issue 44): the source, the schedule and the freeze;
the flat keywords still build them, the repr (so every run key) is what it was, and a
DART of parts runs as the DART of keywords does."""

import dataclasses

import numpy as np
import pytest
from sklearn.linear_model import LogisticRegression

import dartil
from dartil.estimates import (
    EvaluationRollouts,
    ExtraRollouts,
    Freeze,
    HeldOutSteps,
    Measured,
    UpdateSchedule,
)
from dartil.methods import DART, METHODS, make_method
from dartil.noise import SurrogateEstimate

_GRID = (
    "(0.0, 0.1111111111111111, 0.2222222222222222, 0.3333333333333333, 0.4444444444444444, "
    "0.5555555555555556, 0.6666666666666666, 0.7777777777777777, 0.8888888888888888, 1.0)"
)


def _old(**changes) -> str:
    """DART's repr as its 15 flat fields gave it before the parts (dartil 0.2.0)."""
    flat = {
        "epsilon0": "None", "estimation_rollouts": "5", "covariance0": "None",
        "trace_budget": "None", "isotropic": "False", "law": "'others'",
        "update": "'closed-form'", "grid": _GRID, "grid_statistic": "'mean'",
        "estimate_on": "'extra'", "estimation_window": "5", "updates": "None",
        "pooled": "False", "first_update": "1", "freeze_below": "None",
    }  # fmt: skip
    flat.update(changes)
    return "DART(" + ", ".join(f"{k}={v}" for k, v in flat.items()) + ")"


@pytest.mark.parametrize(
    ("params", "old"),
    [
        ({}, _old()),
        ({"estimation_rollouts": 10}, _old(estimation_rollouts="10")),
        (  # the MuJoCo figure's DART
            {
                "covariance0": 0.0,
                "estimate_on": "held-out",
                "estimation_window": 5,
                "updates": [1, 7],
            },
            _old(covariance0="0.0", estimate_on="'held-out'", updates="(1, 7)"),
        ),
        ({"epsilon0": 0.8, "freeze_below": 0.15}, _old(epsilon0="0.8", freeze_below="0.15")),
        (
            {"epsilon0": 0.5, "estimate_on": "evaluation", "pooled": True, "first_update": 0},
            _old(epsilon0="0.5", estimate_on="'evaluation'", pooled="True", first_update="0"),
        ),
        (  # Fig. 4's authors' DART: a C the evaluation source does not use, kept in the key
            {"epsilon0": 0.5, "estimation_rollouts": 10, "estimate_on": "evaluation"},
            _old(epsilon0="0.5", estimation_rollouts="10", estimate_on="'evaluation'"),
        ),
        (  # a window and a pooling the held-out and evaluation sources do not use
            {"estimate_on": "held-out", "pooled": False, "estimation_window": 3},
            _old(estimate_on="'held-out'", estimation_window="3"),
        ),
    ],
)
def test_the_flat_keywords_build_the_parts_and_the_repr_is_what_it_was(params, old):
    dart = make_method("dart", **params)
    assert repr(dart) == old  # (the run key is built from it: checkpoints go on)


def test_parts_and_keywords_are_one_dart_and_not_both():
    by_parts = DART(covariance0=0.0, estimation=HeldOutSteps(3), schedule=UpdateSchedule((7, 1)))
    by_keywords = DART(covariance0=0.0, estimate_on="held-out", estimation_window=3, updates=[1, 7])
    assert by_parts == by_keywords and by_parts.schedule.updates == (1, 7)
    assert DART(estimate_on="evaluation", pooled=True).estimation == EvaluationRollouts(True)
    assert DART(freeze_below=0.15).freeze == Freeze(0.15)
    assert dataclasses.replace(by_parts, epsilon0=None) == by_parts  # (replace keeps parts)
    with pytest.raises(TypeError, match=r"estimation as a part .* or as flat keywords"):
        DART(estimation=ExtraRollouts(3), estimation_rollouts=4)
    with pytest.raises(TypeError, match="positional"):
        DART(0.5, 3)  # (C was once the second positional: now by keyword)
    with pytest.raises(ValueError, match="estimate_on must be one of"):
        DART(estimate_on="nowhere")
    with pytest.raises(ValueError, match=r"window \(DART's estimation_window\) must be"):
        HeldOutSteps(0)
    with pytest.raises(ValueError, match="first_update must be 0 or 1"):
        UpdateSchedule(first_update=2)
    with pytest.raises(ValueError, match="freeze_below must be a positive"):
        Freeze(-1.0)
    with pytest.raises(TypeError, match=r"estimation must be a dartil\.estimates\.EstimateSource"):
        DART(estimation="extra")


def test_names_and_reprs_of_every_source():
    assert DART(0.2, estimate_on="held-out").name == "DART(eps0=0.2, Sigma from 5 held-out demos)"

    class Mine(ExtraRollouts):
        pass

    mine = DART(estimation=Mine(4))
    assert "estimate_on=" + repr(Mine(4)) in repr(mine)  # (its own: not an extra's key)
    assert repr(mine) != repr(DART(estimation_rollouts=4))


def test_no_method_has_more_than_twelve_fields():
    for name, cls in METHODS.items():
        assert len(dataclasses.fields(cls)) <= 12, name


def _estimate(losses, lengths=None):
    losses = np.asarray(losses, float)
    lengths = np.full(len(losses), 10) if lengths is None else np.asarray(lengths)
    return SurrogateEstimate(losses, lengths, 10)


class _Batch:
    """What SurrogateEstimate.of reads of a rollout batch."""

    def __init__(self, losses):
        self.losses = np.asarray(losses, float)
        self.lengths = np.full(len(losses), 10)
        self.error_outer = None


def test_each_source_takes_its_estimate_from_what_it_names_by_hand():
    previous = _estimate([2.0])
    asked = []

    def held_out(window):
        asked.append(window)
        return _estimate([4.0, 6.0])

    measured = Measured(_Batch([1.0, 3.0]), _Batch([5.0]), held_out, previous, 10)
    # C extra rollouts: J_hat = mean(1, 3) = 2; pooled with the previous (2): 2 still, but
    # over three rollouts.
    assert ExtraRollouts(2).estimate(measured).j_hat == pytest.approx(2.0)
    pooled = ExtraRollouts(2, pooled=True).estimate(measured)
    assert pooled.j_hat == pytest.approx(2.0) and len(pooled.losses) == 3
    assert ExtraRollouts(2).extra_rollouts == 2 and not ExtraRollouts.reads_evaluation
    # The evaluation rollouts: J_hat = 5; pooled with the previous: (2 + 5) / 2.
    assert EvaluationRollouts().estimate(measured).j_hat == pytest.approx(5.0)
    assert EvaluationRollouts(pooled=True).estimate(measured).j_hat == pytest.approx(3.5)
    assert EvaluationRollouts().extra_rollouts == 0 and EvaluationRollouts.reads_evaluation
    # The held-out steps of the last 3 demonstrations: the loop's reader, asked for 3.
    assert HeldOutSteps(3).estimate(measured).j_hat == pytest.approx(5.0) and asked == [3]


def test_the_schedule_and_the_freeze_by_hand():
    alg2 = UpdateSchedule()
    assert [alg2.estimates_after(n) for n in range(3)] == [False, True, True]
    assert [alg2.starts(n) for n in range(3)] == [True, True, False]
    driving = UpdateSchedule(first_update=0)
    assert driving.estimates_after(0) and not driving.starts(1)
    authors = UpdateSchedule((1, 7))
    assert [n for n in range(10) if authors.estimates_after(n)] == [0, 6]
    assert not authors.starts(0)  # (a schedule of updates: the estimate decides)
    assert Freeze(0.15).holds(0.1) and not Freeze(0.15).holds(0.15)


def test_a_dart_of_parts_runs_as_the_dart_of_keywords(make_grid, grid_supervisor):
    """Same seed, same history: the parts change how DART is spelled, not what it does."""

    def run(method):
        return dartil.train(
            make_grid, grid_supervisor, LogisticRegression(max_iter=200), method,
            iterations=3, batch_size=2, eval_rollouts=2, seed=4,
        )  # fmt: skip

    by_parts = run(DART(0.3, estimation=EvaluationRollouts(pooled=True)))
    by_keywords = run(DART(0.3, estimate_on="evaluation", pooled=True))
    assert by_parts.history == by_keywords.history
    assert by_parts.history[-1].extra_rollouts == 0  # (the evaluations: no extra queries)
    extra = run(DART(0.3, estimation=ExtraRollouts(3)))
    assert extra.history[-1].extra_rollouts == 3 * 2  # (after the fits of n = 1 and 2)
