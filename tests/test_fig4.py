"""Fig. 4 in the figure runner: the driving spec end to end at a tiny scale, via the CLI."""

import dataclasses
import json

import pandas as pd
import pytest
from tests.forked_cli import DARTIL, run_cli

from dartil.backends import BackendConfig
from dartil.experiments.claims import demonstrations_to_match
from dartil.experiments.runner import run_figure
from dartil.experiments.specs import FigureSpec, MethodSpec, figure_spec


def tiny_fig4() -> FigureSpec:
    """The fig4 spec with a few rollouts, 24 x 24 images and one iteration after the first."""
    spec = figure_spec("fig4", "quick")
    panel = spec.panels[0]
    methods = tuple(
        dataclasses.replace(
            m,
            batch_size=None if m.batch_size is None else 1,
            params={**m.params, "estimation_rollouts": 2} if m.method == "dart" else m.params,
        )
        for m in panel.methods
    )
    panel = dataclasses.replace(
        panel, batch_size=2, iterations=2, learner_options={"epochs": 1}, methods=methods
    )
    return dataclasses.replace(
        spec,
        panels=(panel,),
        environments=2,
        eval_rollouts=2,
        env_options={"image_size": 24, "pixels_per_meter": 0.8, "horizon": 30},
    )


def test_fig4_spec_follows_the_paper():
    paper = figure_spec("fig4", "paper")
    (panel,) = paper.panels
    assert (paper.domain, paper.metric, paper.environments, paper.eval_rollouts) == (
        "driving",
        "reward",
        20,
        20,
    )
    assert (panel.batch_size, panel.iterations, panel.learner) == (100, 4, "cnn")
    assert paper.env_options == {"image_size": 300, "pixels_per_meter": 10.0}
    assert paper.count_extra_rollouts
    by_label = {m.label: m for m in panel.methods}
    assert list(by_label) == ["Supervised", "DAgger", "DAgger-50", "50/50", "DART"]
    assert by_label["DAgger-50"].batch_size == 50
    dart = by_label["DART"]
    assert (dart.method, dart.params) == ("dart", {"epsilon0": 0.5, "estimation_rollouts": 10})
    quick = figure_spec("fig4", "quick")
    assert quick.environments < paper.environments
    assert "Quick scale" in quick.notes and "64 x 64" in quick.notes
    assert FigureSpec.from_dict(json.loads(json.dumps(quick.to_dict()))) == quick


def test_fig4_cli_end_to_end_and_resume(tmp_path):
    spec = tiny_fig4()
    path = tmp_path / "fig4.json"
    path.write_text(json.dumps(spec.to_dict()))
    out = tmp_path / "runs"
    command = [DARTIL, "reproduce", str(path), "--out", str(out), "--jobs", "2"]
    result = run_cli(command, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "the paper's claims" in result.stdout and "trials" in result.stdout
    table = pd.read_csv(out / "fig4" / "results.csv")
    # 2 trials x 5 methods x 3 records
    assert len(table) == 2 * 5 * 3
    dart = table[table["method"] == "DART"]
    # DART's 2 estimation rollouts after fit 1 count on the x-axis.
    assert list(dart[dart["environment"] == 0]["x"]) == [1, 3 + 2, 5 + 2]
    half = table[table["method"] == "DAgger-10"]
    assert list(half[half["environment"] == 0]["demonstrations"]) == [1, 2, 3]
    assert (table["reward"] <= 30).all() and (table["supervisor_return"] > 0).all()
    assert not any((out / "fig4" / "frames").iterdir()), "a cell left its frames on disk"
    assert (out / "fig4" / "fig4.png").stat().st_size > 1000
    status = [DARTIL, "status", str(out / "fig4"), "--results"]
    shown = run_cli(status, check=True).stdout
    assert "claims against the finished cells so far" in shown
    # A lost cell is recomputed, the same, by --resume at the same --jobs.
    lost = out / "fig4" / "cells" / "p0-m04-e001.csv"
    before = pd.read_csv(lost)
    lost.unlink()
    result = run_cli([*command, "--resume"], timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    pd.testing.assert_frame_equal(pd.read_csv(lost), before)


def test_demonstrations_to_match_on_a_hand_made_table():
    rows = []
    for trial, offset in ((0, -1.0), (1, 1.0)):
        for n, (x_dagger, r_dagger, x_dart, r_dart) in enumerate(
            [(1, 10, 1, 10), (101, 30, 111, 50), (201, 40, 221, 60), (301, 55, 331, 62)]
        ):
            rows.append(("DAgger", trial, n, x_dagger, r_dagger + offset, 70.0))
            rows.append(("DART", trial, n, x_dart, r_dart + offset, 70.0))
    frame = pd.DataFrame(
        rows, columns=["method", "environment", "iteration", "x", "reward", "supervisor_return"]
    )
    frame["panel"], frame["surrogate_loss_rate"], frame["epsilon"] = "M", 0.0, 0.0
    # DAgger ends at 55; DART first reaches it at iteration 2 (60), x = 221.
    assert demonstrations_to_match(frame, "DART", "DAgger") == (221.0, 301.0)
    assert demonstrations_to_match(frame, "DAgger", "DART") == (None, 331.0)


def test_fig4_claims_on_a_hand_made_table():
    """Each of the paper's Fig. 4 claims, worked out here from a two-trial table (trial
    values 1 below and 1 above each mean: a standard error of exactly 1)."""
    from dartil.experiments.claims import claims

    spec = figure_spec("fig4", "quick")  # M = 20 and DAgger-10
    lines = {  # label: (x per iteration, mean reward per iteration, J/T)
        "Supervised": ((1, 21, 41), (10, 15, 20), 0.4),
        "DAgger": ((1, 21, 41), (10, 30, 55), 0.2),
        "DAgger-10": ((1, 11, 21), (10, 35, 45), 0.25),
        "50/50": ((1, 21, 41), (10, 20, 30), 0.3),
        "DART": ((1, 23, 45), (10, 40, 60), 0.1),
    }
    rows = [
        (label, trial, n, x, reward + offset, loss)
        for label, (xs, rewards, loss) in lines.items()
        for trial, offset in ((0, -1.0), (1, 1.0))
        for n, (x, reward) in enumerate(zip(xs, rewards, strict=True))
    ]
    frame = pd.DataFrame(
        rows,
        columns=["method", "environment", "iteration", "x", "reward", "surrogate_loss_rate"],
    )
    frame["panel"], frame["epsilon"], frame["supervisor_return"] = "M = 20", 0.0, 70.0
    measured = [claim.measured for claim in claims(frame, spec)]
    assert measured == [
        "45 of DAgger's 41: 110% (10% more)",  # DART's 60 is the first at DAgger's 55
        "DART 60.0 +- 1.0 (J/T 0.10); DAgger 55.0 +- 1.0 (J/T 0.20); 50/50 30.0 +- 1.0 "
        "(J/T 0.30); Supervised 20.0 +- 1.0 (J/T 0.40) (2 trials each)",
        "DART 40.0 +- 1.0, DAgger 30.0 +- 1.0",
        "at 21: DAgger-10 45.0 +- 1.0, DAgger 30.0 +- 1.0",
        "70.0",
    ]
    # A run in progress, DAgger's cells not finished yet: no claims (and no error).
    assert claims(frame[frame["method"] != "DAgger"], spec) == []


def test_driving_spec_errors_are_clear():
    with pytest.raises(ValueError, match="domain must be one of"):
        dataclasses.replace(figure_spec("fig4", "quick"), domain="moon")
    with pytest.raises(ValueError, match="metric must be one of"):
        dataclasses.replace(figure_spec("fig4", "quick"), metric="joy")
    with pytest.raises(ValueError, match="batch_size must be a positive integer"):
        MethodSpec("x", "dagger", batch_size=0)
    with pytest.raises(ValueError, match="scale must be one of"):
        figure_spec("fig4", "huge")


def test_fig4_table_is_the_same_with_the_processes_backend(tmp_path):
    spec = tiny_fig4()
    (panel,) = spec.panels
    small = dataclasses.replace(
        spec,
        environments=1,
        panels=(dataclasses.replace(panel, iterations=1, methods=panel.methods[::4]),),
    )  # Supervised and DART, one trial
    serial = run_figure(small, tmp_path / "serial")
    parallel = run_figure(small, tmp_path / "processes", backend=BackendConfig("processes", 2))
    pd.testing.assert_frame_equal(serial, parallel)
