"""The figure runner: specs, resume after a crash, parallel jobs, plots, and bad input."""

import dataclasses
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pandas as pd
import pytest
from tests.forked_cli import DARTIL, run_cli

from dartil.experiments.plots import final_summary, plot_figure
from dartil.experiments.runner import run_figure
from dartil.experiments.specs import FIGURES, FigureSpec, MethodSpec, Panel, figure_spec


def tiny_spec(environments: int = 3) -> FigureSpec:
    methods = (
        MethodSpec("Supervised", "bc"),
        MethodSpec("DAgger", "dagger"),
        MethodSpec("DART eps0=0.5", "dart", {"epsilon0": 0.5, "estimation_rollouts": 2}),
    )
    return FigureSpec(
        name="tiny",
        title="tiny",
        panels=(
            Panel("M = 2", batch_size=2, iterations=2, learner="linear-svc", methods=methods),
            Panel("tree", batch_size=2, iterations=1, learner="tree", methods=methods[:1]),
        ),
        environments=environments,
        eval_rollouts=2,
    )


def test_runner_end_to_end(tmp_path):
    spec = tiny_spec()
    frame = run_figure(spec, tmp_path)
    # 3 environments x (3 methods x 3 records + 1 method x 2 records)
    assert len(frame) == 3 * (3 * 3 + 2)
    assert set(frame["method"]) == {"Supervised", "DAgger", "DART eps0=0.5"}
    for column in (
        "figure",
        "panel",
        "environment",
        "iteration",
        "demonstrations",
        "extra_rollouts",
        "epsilon",
        "beta",
        "reward",
        "normalized_reward",
        "surrogate_loss",
    ):
        assert column in frame
    directory = tmp_path / "tiny"
    assert FigureSpec.from_dict(json.loads((directory / "spec.json").read_text())) == spec
    meta = json.loads((directory / "meta.json").read_text())
    assert meta["seed"] == 0 and meta["dartil_version"]
    pd.testing.assert_frame_equal(pd.read_csv(directory / "results.csv"), frame)
    summary = final_summary(frame)
    assert len(summary) == 4
    paths = plot_figure(frame, spec, directory / "tiny")
    assert [p.suffix for p in paths] == [".png", ".svg"]
    assert all(p.stat().st_size > 1000 for p in paths)
    assert paths[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_jobs_do_not_change_the_table(tmp_path):
    spec = tiny_spec()
    one = run_figure(spec, tmp_path / "one", jobs=1)
    two = run_figure(spec, tmp_path / "two", jobs=2)
    pd.testing.assert_frame_equal(one, two)


def test_resume_recomputes_only_missing_cells(tmp_path):
    spec = tiny_spec()
    full = run_figure(spec, tmp_path / "full")
    partial = tmp_path / "partial"
    run_figure(spec, partial)
    cells = sorted((partial / "tiny" / "cells").glob("*.csv"))
    kept = [cell.stat().st_mtime_ns for cell in cells[:3]]
    for cell in cells[3:]:
        cell.unlink()
    (partial / "tiny" / "results.csv").unlink()
    (partial / "tiny" / "cells" / ".p0-m00-e002.csv.abc.tmp").write_text("half a fi")
    with pytest.raises(FileExistsError, match="pass --resume"):
        run_figure(spec, partial)
    resumed = run_figure(spec, partial, resume=True)
    pd.testing.assert_frame_equal(resumed, full)
    assert [cell.stat().st_mtime_ns for cell in cells[:3]] == kept  # none recomputed


def test_resume_refuses_a_different_spec(tmp_path):
    run_figure(tiny_spec(2), tmp_path)
    with pytest.raises(ValueError, match="different spec"):
        run_figure(tiny_spec(3), tmp_path, resume=True)


def test_sigkill_then_resume_gives_the_uninterrupted_table(tmp_path, plain_output):
    spec = tiny_spec(environments=8)
    spec_file = tmp_path / "tiny.json"
    spec_file.write_text(json.dumps(spec.to_dict()))
    reference = run_figure(spec, tmp_path / "reference")

    out = tmp_path / "killed"
    process = subprocess.Popen(
        [DARTIL, "reproduce", str(spec_file), "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    cells = out / "tiny" / "cells"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(cells.glob("*.csv"))) < 3:
        time.sleep(0.05)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    finished = len(list(cells.glob("*.csv")))
    assert 3 <= finished < 8 * 4, "the kill should land mid-run"
    assert not (out / "tiny" / "results.csv").exists()

    result = run_cli(
        [DARTIL, "reproduce", str(spec_file), "--out", str(out), "--resume"],
        timeout=300,
        env=plain_output,  # (the progress lines are for a log, not a terminal)
    )
    assert result.returncode == 0, result.stdout + result.stderr
    pd.testing.assert_frame_equal(pd.read_csv(out / "tiny" / "results.csv"), reference)
    assert (out / "tiny" / "tiny.png").stat().st_size > 1000
    # Not on a terminal, progress is a line per finished task, from the kept cells on.
    lines = [line for line in result.stdout.splitlines() if " cells: " in line]
    assert lines[0].startswith(f"tiny cells: {finished}/32 done")
    assert lines[-1].startswith("tiny cells: 32/32 done")


def test_figure_specs_follow_the_paper():
    fig1 = figure_spec("fig1", "paper")
    assert fig1.environments == 50 and fig1.eval_rollouts == 20
    assert [p.batch_size for p in fig1.panels] == [10, 20]
    labels = [m.label for m in fig1.panels[0].methods]
    assert labels == ["Supervised", "DAgger", "50/50", "DART eps0=0.4", "DART eps0=0.5"]
    grid = figure_spec("fig1", "paper", dagger_beta_grid=True)
    assert len(grid.panels[0].methods) == 5 + 9
    fig2 = figure_spec("fig2", "paper")
    assert [m.params["epsilon"] for m in fig2.panels[0].methods] == [e / 10 for e in range(1, 10)]
    assert {m.method for m in fig2.panels[1].methods} == {"dart"}
    quick = figure_spec("fig2", "quick").panels[0].methods
    assert [m.params["epsilon"] for m in quick] == [0.2, 0.5, 0.8]
    fig5 = figure_spec("fig5", "quick")
    assert [p.learner for p in fig5.panels] == ["linear-svc", "tree"]
    assert len(fig5.panels[0].methods) == 11 and fig5.environments == 4
    assert set(FIGURES) == {
        *("fig1", "fig2", "fig4", "fig5", "lunar", "ablation", "fig4-ablation", "mujoco"),
        *("mujoco-random", "mujoco-caps", "mujoco-caps-walker2d"),
        *("interactive-gridworld", "interactive-lunar", "interactive-hopper"),
        *(
            "interactive-gridworld-thrifty",
            "interactive-lunar-thrifty",
            "interactive-hopper-thrifty",
        ),
    }


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: figure_spec("fig9"), "figure must be one of"),
        (lambda: figure_spec("fig1", "huge"), "scale must be one of"),
        (lambda: FigureSpec.from_dict({"name": "x"}), "malformed figure spec"),
        (lambda: MethodSpec("a", "magic"), "method 'a': method must be one of"),
        (lambda: MethodSpec("a", "dart", {"epsilon": 0.5}), "method 'a': .*bad parameters"),
        (lambda: MethodSpec("a", "fixed", {"epsilon": 2.0}), r"epsilon must be in \[0, 1\]"),
        (
            lambda: FigureSpec.from_dict(
                {
                    **tiny_spec().to_dict(),
                    "panels": [
                        {
                            **tiny_spec().to_dict()["panels"][0],
                            "methods": [{"label": "a", "kind": "bc"}],
                        }
                    ],
                }
            ),
            "format of dartil 0.1",
        ),
        (lambda: Panel("p", 0, 1, "linear-svc", ()), "batch_size must be a positive integer"),
        (lambda: Panel("p", 1, 1, "forest", ()), "learner must be one of"),
    ],
)
def test_malformed_specs_get_clear_errors(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_cli_reports_bad_spec_files(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    result = run_cli([DARTIL, "reproduce", str(bad)])
    assert result.returncode == 2 and "not valid JSON" in result.stderr
    result = run_cli([DARTIL, "reproduce", "fig7"])
    assert result.returncode == 2 and "figure must be one of" in result.stderr


@pytest.mark.slow
@pytest.mark.parametrize("figure", ["fig1", "fig2", "fig5"])
def test_quick_reproductions_run(tmp_path, figure):
    """Fig. 1 by its name, as `make demo` runs it; Figs. 2 and 5 from their quick specs
    written as JSON with 2 of their 4 environments (the same panels, lines, plot and
    claims, in half the time)."""
    if figure == "fig1":
        given, environments = figure, 4
    else:
        spec = dataclasses.replace(figure_spec(figure, "quick"), environments=2)
        given, environments = str(tmp_path / f"{figure}.json"), 2
        Path(given).write_text(json.dumps(spec.to_dict()))
    result = run_cli(
        [DARTIL, "reproduce", given, "--jobs", "2", "--out", str(tmp_path / "out")],
        timeout=900,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert (tmp_path / "out" / figure / f"{figure}.png").stat().st_size > 1000
    table = pd.read_csv(tmp_path / "out" / figure / "results.csv")
    assert table["environment"].nunique() == environments
    assert "the paper's claims" in " ".join(result.stdout.split())


def test_lines_are_found_by_method_and_parameters():
    fig1 = figure_spec("fig1", "quick", dagger_beta_grid=True)
    small = fig1.panel(batch_size=10)
    assert small.line("dagger").label == "DAgger"  # the fewest parameters: the indicator
    assert small.line("dagger", beta=0.3).label == "DAgger beta=0.3"
    assert small.line("dart", epsilon0=0.4).label == "DART eps0=0.4"
    with pytest.raises(KeyError):
        small.line("dart", epsilon0=0.9)
    with pytest.raises(KeyError):
        fig1.panel(learner="linear-svc")  # both panels
    fig2 = figure_spec("fig2", "quick")
    panel, line = fig2.line("fixed", epsilon=0.8)
    assert panel.name == "A: fixed eps" and line.label == "eps=0.8"
    fig4 = figure_spec("fig4", "quick")
    assert fig4.panels[0].line("dagger", batch_size=10).label == "DAgger-10"


def test_status_shows_the_results_of_the_finished_cells_so_far(tmp_path, plain_output):
    from dartil.experiments.runner import finished_results
    from dartil.machine import describe, summary

    spec = tiny_spec(environments=3)
    run_figure(spec, tmp_path)
    run = tmp_path / spec.run_name
    _, whole = finished_results(run)  # every cell: the run's results.csv, row for row
    assert whole.to_csv(index=False) == (run / "results.csv").read_text()
    (run / "cells" / "p0-m01-e002.csv").unlink()  # DAgger's third trial: not finished
    (run / "cells" / "p0-m00-e001.csv").write_text("torn")  # unsound: does not count
    _, frame = finished_results(run)
    counted = frame.groupby(["panel", "method"])["environment"].unique()
    assert sorted(counted[("M = 2", "DAgger")]) == [0, 1]
    assert sorted(counted[("M = 2", "Supervised")]) == [0, 2]
    assert sorted(counted[("tree", "Supervised")]) == [0, 1, 2]
    table = tmp_path / "tables" / "so-far.csv"
    table.parent.mkdir()  # (a missing directory is refused before any work)
    asked = ["--results", "--plot", str(tmp_path / "so-far.png"), "--table", str(table)]
    shown = run_cli(
        [DARTIL, "status", str(run), *asked],
        env={**plain_output, "COLUMNS": "200"},
        check=True,
    ).stdout
    assert "M = 2:" in shown and "tree:" in shown
    assert "plot of the results so far" in shown and (tmp_path / "so-far.png").stat().st_size
    # The table: the finished cells' rows, as the run's own results.csv holds them.
    assert f"table of the results so far: {table} ({len(frame)} rows)" in shown
    assert table.read_text() == frame.to_csv(index=False)
    assert table.read_text().splitlines()[0] == (run / "results.csv").read_text().splitlines()[0]
    refused = run_cli([DARTIL, "status", str(run), "--table", str(tmp_path)])
    assert refused.returncode == 2 and "is a directory; give a file name" in refused.stderr
    # The plot says how many trials each line holds where it is fewer than the spec's.
    import matplotlib

    with matplotlib.rc_context({"svg.fonttype": "none"}):  # (text kept as text)
        (svg,) = [p for p in plot_figure(frame, spec, tmp_path / "text") if p.suffix == ".svg"]
    drawn = svg.read_text()
    assert "DAgger (2 of 3)" in drawn and "Supervised (2 of 3)" in drawn
    assert "so far 10 of its 12 cells" in drawn and "Supervised (3 of 3)" not in drawn
    assert "tiny, 3 environments; so far" in drawn
    # Each iteration of DAgger over its two finished trials, worked out here, on its row.
    rows = [[c.strip() for c in line.split("│")[1:-1]] for line in shown.splitlines()]
    dagger = {r[1]: r for r in rows if len(r) == 7 and r[0] == "DAgger"}
    assert sorted(dagger) == ["0", "1", "2"]
    for iteration, row in dagger.items():
        values = frame[(frame["method"] == "DAgger") & (frame["iteration"] == int(iteration))]
        values = values[spec.metric]
        assert row[3] == "2"  # trials
        assert row[4] == f"{values.mean():.4g} +- {values.std() / 2**0.5:.2g}"
    # Where the cells were computed: this machine, as each cell's header records it.
    first = (run / "cells" / "p0-m00-e000.csv").read_text().splitlines()[0]
    header = json.loads(first.removeprefix("# dartil-cell "))
    assert header["machine"]["cpu"] == describe()["cpu"]
    assert header["machine"]["vector"] == describe()["vector"]
    done = len(list((run / "cells").glob("*.csv"))) - 1  # less the unsound one
    assert f"computed on {summary(header['machine'])}: {done} cells" in shown
    empty = tmp_path / "empty" / spec.run_name
    empty.mkdir(parents=True)
    (empty / "spec.json").write_text((run / "spec.json").read_text())
    none = run_cli([DARTIL, "status", str(empty), "--results"])
    assert "no finished cells yet" in none.stdout


def test_the_plot_title_names_the_count_of_runs_once():
    from dataclasses import replace

    assert tiny_spec().heading == "tiny, 3 environments"
    said = replace(tiny_spec(), title="tiny: 3 environments (trees)")
    assert said.heading == "tiny: 3 environments (trees)"
    assert replace(said, environments=2).heading == "tiny: 3 environments (trees), 2 environments"


def test_a_figure_computed_in_parts_on_two_machines_is_the_figure_in_one_go(tmp_path):
    spec = tiny_spec()
    whole = run_figure(spec, tmp_path / "whole")
    first, second = tmp_path / "first", tmp_path / "second"
    progress = []
    assert (
        run_figure(spec, first, cells=["*-e000", "p1-*"], on_progress=lambda *p: progress.append(p))
        is None
    )  # others to come
    assert progress[0] == (0, 6) and progress[-1] == (6, 6)  # the chosen cells' progress
    done = sorted(path.stem for path in (first / spec.run_name / "cells").glob("*.csv"))
    assert done == ["p0-m00-e000", "p0-m01-e000", "p0-m02-e000"] + [
        f"p1-m00-e00{e}" for e in range(3)
    ]
    assert not (first / spec.run_name / "results.csv").exists()
    assert run_figure(spec, second, cells=["p0-*-e001", "p0-*-e002"]) is None
    for path in (second / spec.run_name / "cells").glob("*.csv"):  # gathered in one place
        (first / spec.run_name / "cells" / path.name).write_bytes(path.read_bytes())
    cells = sorted((first / spec.run_name / "cells").glob("*.csv"))
    written = [path.stat().st_mtime_ns for path in cells]
    gathered = run_figure(spec, first, resume=True)
    assert [path.stat().st_mtime_ns for path in cells] == written  # nothing recomputed
    pd.testing.assert_frame_equal(gathered, whole)
    assert (first / spec.run_name / "results.csv").read_text() == (
        (tmp_path / "whole" / spec.run_name / "results.csv").read_text()
    )


def test_cells_that_match_nothing_are_named(tmp_path):
    spec = tiny_spec()
    with pytest.raises(ValueError, match=r"'p9-\*' matches none of tiny's cells.*p0-m00-e000"):
        run_figure(spec, tmp_path, cells=["p0-m00-e000", "p9-*"])
    with pytest.raises(TypeError, match="a list of patterns, not the string 'p0-m00-e000'"):
        run_figure(spec, tmp_path / "other", cells="p0-m00-e000")


@pytest.mark.slow
def test_reproduce_computes_the_chosen_cells_only(tmp_path):
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(tiny_spec().to_dict()))
    out = tmp_path / "runs"
    command = [DARTIL, "reproduce", str(path), "--out", str(out), "--jobs", "2"]
    result = run_cli([*command, "--cells", "p0-m00-e001,p1-*"])
    assert result.returncode == 0, result.stdout + result.stderr
    assert "the chosen cells are done" in result.stdout
    cells = sorted(path.stem for path in (out / "tiny" / "cells").glob("*.csv"))
    assert cells == ["p0-m00-e001", "p1-m00-e000", "p1-m00-e001", "p1-m00-e002"]
    assert not (out / "tiny" / "results.csv").exists()
    for bad, says in ((",", "comma-separated cell names"), ("p0-m09-*", "matches none")):
        refused = run_cli([*command, "--resume", "--cells", bad])
        assert refused.returncode != 0 and says in refused.stderr, refused.stderr
    finished = run_cli([*command, "--resume"])
    assert finished.returncode == 0, finished.stdout + finished.stderr
    assert (out / "tiny" / "results.csv").exists()


def test_resume_compares_specs_as_the_cells_are_keyed_and_spares_unchosen_cells(tmp_path):
    """A spec that differs only as 1 from 1.0 is another spec to the cells, so --resume
    refuses it rather than recomputing every cell; a spec built with lists resumes; and a
    run with `cells` never removes a file outside them, sound or not."""
    import dataclasses
    import warnings

    def with_beta(beta):
        tiny = tiny_spec(environments=2)
        methods = list(tiny.panels[0].methods)
        methods[1] = MethodSpec("DAgger", "dagger", {"beta": beta})
        first = dataclasses.replace(tiny.panels[0], methods=tuple(methods))
        return dataclasses.replace(tiny, panels=(first, tiny.panels[1]))

    spec, floats = with_beta(1), with_beta(1.0)
    assert spec == floats  # (as dataclasses: 1 == 1.0)
    run_figure(spec, tmp_path)
    cells = sorted((tmp_path / "tiny" / "cells").glob("*.csv"))
    before = {path: path.read_bytes() for path in cells}
    with pytest.raises(ValueError, match="holds a run of a different spec"):
        run_figure(floats, tmp_path, resume=True)
    lists = dataclasses.replace(spec, panels=list(spec.panels))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no cell is found unsound
        run_figure(lists, tmp_path, resume=True)
    assert {path: path.read_bytes() for path in cells} == before
    bad = tmp_path / "tiny" / "cells" / "p0-m01-e001.csv"
    bad.write_text("not a cell")
    with pytest.warns(RuntimeWarning, match="p0-m00-e000.csv is not sound"):
        (tmp_path / "tiny" / "cells" / "p0-m00-e000.csv").write_text("not a cell either")
        run_figure(spec, tmp_path, resume=True, cells=["p0-m00-e000"])
    assert bad.read_text() == "not a cell"  # outside the chosen cells: left alone
    assert not (tmp_path / "tiny" / "results.csv").exists()  # it no longer matched


def test_a_plot_keeps_the_dots_in_its_name(tmp_path):
    import matplotlib.pyplot as plt

    from dartil.experiments.plots import save_figure

    cases = (("fig.v2.png", "fig.v2"), ("fig.v2", "fig.v2"), ("fig.SVG", "fig"), ("f.pdf", "f"))
    for given, stem in cases:
        written = save_figure(plt.figure(), tmp_path / given)
        assert [p.name for p in written] == [f"{stem}.png", f"{stem}.svg"]
        assert all(p.stat().st_size > 0 for p in written)


def test_headings_and_the_fig1_claim_read_as_sentences():
    from dartil.experiments.claims import _change

    assert tiny_spec(environments=1).heading == "tiny, 1 environment"
    assert tiny_spec(environments=2).heading == "tiny, 2 environments"
    assert (_change(0.45), _change(-0.16)) == ("0.45 lower", "0.16 higher")


def _hand_made(spec, final, loss=lambda panel, line: 0.2):
    """A two-environment results table of ``spec``'s lines: iteration 1 ends at
    ``final(panel, line)`` (the environments 0.01 below and above it), at x = 1 + M."""
    rows = [
        {
            "panel": panel.name,
            "method": line.label,
            "environment": environment,
            "iteration": iteration,
            "x": 1 + iteration * panel.batch_size,
            "normalized_reward": (final(panel, line) if iteration else 0.0) + offset,
            "surrogate_loss_rate": loss(panel, line),
            "epsilon": line.params.get("epsilon", 0.0),
        }
        for panel in spec.panels
        for line in panel.methods
        for environment, offset in ((0, -0.01), (1, 0.01))
        for iteration in (0, 1)
    ]
    return pd.DataFrame(rows)


def test_the_grid_world_claims_on_hand_made_tables():
    """Figs. 1, 2 and 5: each claim's numbers, worked out here from a made-up table."""
    from dartil.experiments.claims import claims

    fig1 = figure_spec("fig1", "quick")
    finals = {  # (M, label): final normalised reward
        (10, "DAgger"): 0.9, (20, "DAgger"): 0.6, (10, "DART eps0=0.5"): 0.8,
        (20, "DART eps0=0.5"): 0.82, (20, "Supervised"): 0.3, (20, "50/50"): 0.5,
    }  # fmt: skip
    table = _hand_made(fig1, lambda panel, line: finals.get((panel.batch_size, line.label), 0.7))
    assert [claim.measured for claim in claims(table, fig1)] == [
        "DAgger 0.30 lower at M = 20, DART (eps0 0.5) 0.02 higher",
        "0.30",
        "50/50 0.50, DAgger 0.60, DART 0.82",
        "DAgger n/a -> n/a; DART n/a -> n/a",  # (no line reaches x = 61 here)
        "DAgger n/a -> n/a; DART n/a -> n/a",
    ]
    # With both panels' iteration 1 moved to x = 61, the claim at 61 compares them.
    at_21 = table.copy()
    at_21.loc[at_21["x"] == 11, "x"] = 61
    at_21.loc[at_21["x"] == 21, "x"] = 61
    assert claims(at_21, fig1)[3].measured == (
        "DAgger 0.90 +- 0.01 -> 0.60 +- 0.01; DART 0.80 +- 0.01 -> 0.82 +- 0.01"
    )

    fig2 = figure_spec("fig2", "quick")
    values = {"eps=0.2": 0.5, "eps=0.5": 0.75, "eps=0.8": 0.25, "eps0=0.5": 0.7, "eps0=0.8": 0.61}
    table = _hand_made(fig2, lambda panel, line: values.get(line.label, 0.4))
    assert [claim.measured for claim in claims(table, fig2)] == [
        "0.25", "0.61", "eps = 0.5, +0.05",
    ]  # fmt: skip

    fig5 = figure_spec("fig5", "quick")
    best = {"linear-svc": 0.6, "tree": 0.1}  # each panel's best fixed eps

    def value(panel, line):
        return 0.9 - abs(line.params["epsilon"] - best[panel.learner])

    def loss(panel, line):
        return {"linear-svc": 0.21, "tree": 0.04}[panel.learner] + line.params["epsilon"] / 100

    table = _hand_made(fig5, value, loss)
    assert [claim.measured for claim in claims(table, fig5)] == ["0.6", "0.22", "0.1", "0.04"]


def test_torch_threads_share_the_cpus_unless_omp_num_threads_says(monkeypatch):
    from dartil.experiments.runner import torch_threads

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr("os.cpu_count", lambda: 8)
    assert [torch_threads(jobs) for jobs in (1, 2, 3, 16)] == [8, 4, 2, 1]
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # two `reproduce --cells` side by side
    assert torch_threads(1) == 1
    for unusable in ("", "0", "two"):
        monkeypatch.setenv("OMP_NUM_THREADS", unusable)
        assert torch_threads(2) == 4
