"""One object describes a run (issue 44): RunConfig checks itself, names the run (its
key, a checkpoint's), says what trackers log, runs through ``train(config)`` exactly as
the keyword form does, and round-trips through JSON, from Python and from the CLI."""

import json

import pytest
from sklearn.svm import LinearSVC
from tests.forked_cli import DARTIL, run_cli

import dartil
from dartil.run_config import Budget, DataOptions, Persistence, RunConfig

GRID = "dartil/GridWorld-v0"


def _config(make_grid, grid_supervisor, **changes) -> RunConfig:
    values = dict(
        env=make_grid,
        supervisor=grid_supervisor,
        learner=LinearSVC(),
        method=dartil.DART(epsilon0=0.5),
        budget=Budget(iterations=2, batch_size=2, eval_rollouts=3),
        seed=4,
    )
    return RunConfig(**{**values, **changes})


def test_train_of_a_config_is_the_keyword_form(make_grid, grid_supervisor):
    config = _config(make_grid, grid_supervisor)
    by_config = dartil.train(config)
    by_keywords = dartil.train(
        make_grid,
        grid_supervisor,
        LinearSVC(),
        dartil.DART(epsilon0=0.5),
        iterations=2,
        batch_size=2,
        eval_rollouts=3,
        seed=4,
    )
    assert by_config.history == by_keywords.history
    assert [r.iteration for r in by_config.history] == [0, 1, 2]


def test_a_config_is_the_whole_run(make_grid, grid_supervisor):
    config = _config(make_grid, grid_supervisor)
    with pytest.raises(TypeError, match="iterations, seed given beside it"):
        dartil.train(config, iterations=3, seed=1)
    with pytest.raises(TypeError, match="train\\(\\) needs method, batch_size"):
        dartil.train(make_grid, grid_supervisor, LinearSVC(), iterations=2)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"normalization": "max"}, "normalization must be one of"),
        ({"seed": -1}, "seed"),
        ({"method": "dart"}, "method must be a dartil method"),
        ({"budget": {"iterations": 2}}, "budget must be a dartil Budget"),
        ({"data": None}, "data must be a dartil DataOptions"),
        ({"backend": 3}, "backend must be a name, a BackendConfig or a Backend"),
        ({"supervisor": 42}, "supervisor must have an act"),
        ({"env": 7}, "env must be a Gymnasium id"),
    ],
)
def test_a_bad_part_is_one_line_naming_it(make_grid, grid_supervisor, changes, message):
    with pytest.raises((TypeError, ValueError), match=message) as error:
        _config(make_grid, grid_supervisor, **changes)
    assert "\n" not in str(error.value)


def test_the_keyword_forms_checkpoint_is_the_configs(make_grid, grid_supervisor, tmp_path):
    """The key of a config of objects is the one train() gave such a run before configs:
    a checkpoint the keyword form wrote is resumed by train(config), and a config that
    differs (another seed) is refused."""
    dartil.train(
        make_grid, grid_supervisor, LinearSVC(), dartil.DART(epsilon0=0.5),
        iterations=2, batch_size=2, eval_rollouts=3, seed=4, checkpoint=tmp_path,
    )  # fmt: skip
    resumed = []
    config = _config(make_grid, grid_supervisor, persistence=Persistence(checkpoint=tmp_path))
    dartil.train(config, callbacks=[lambda record, times: resumed.append(times.replayed)])
    assert resumed == [True, True, True]  # all three read back, none computed again
    other = config.replace(seed=5)
    with pytest.raises(ValueError, match="another run"):
        dartil.train(other)


def test_the_json_form_round_trips_and_names_the_run():
    form = {
        "env": {"name": GRID, "options": {"layout_seed": 3}},
        "supervisor": {"name": "tabular", "options": {}},
        "learner": {"name": "tree", "options": {"max_depth": 4}},
        "method": {"name": "dart", "options": {"epsilon0": 0.3}},
        "budget": {"iterations": 1, "batch_size": 2, "eval_rollouts": 2},
        "data": {"clip_supervisor": False},
        "backend": {"backend": "serial"},
        "persistence": {"checkpoint": None, "save_data": None},
        "normalization": "auto",
        "seed": 2,
    }
    config = RunConfig.from_dict(form)
    assert config.to_dict() == form
    assert RunConfig.from_dict(json.loads(json.dumps(config.to_dict()))).key() == config.key()
    assert config.method == dartil.DART(epsilon0=0.3)
    assert config.learner.get_params()["max_depth"] == 4
    assert config.tracked_config()["env.layout_seed"] == 3
    assert config.tracked_config()["learner.max_depth"] == 4
    later = config.replace(seed=7, budget=Budget(2, 2, 2))
    assert later.to_dict()["seed"] == 7 and later.to_dict()["budget"]["iterations"] == 2
    assert later.key() != config.key()
    run = dartil.train(config)
    assert run.seed == 2 and len(run.history) == 2


def test_a_config_of_objects_has_no_json_form(make_grid, grid_supervisor):
    config = _config(make_grid, grid_supervisor)
    with pytest.raises(ValueError, match="only a config made from names"):
        config.to_dict()
    assert config.tracked_config()["method"] == config.method.name


@pytest.mark.parametrize(
    ("form", "message"),
    [
        ([], "a run config is a JSON object"),
        ({"env": {}}, "missing supervisor"),
        ({"seeds": 1}, "unknown seeds"),
    ],
)
def test_a_malformed_json_form_is_one_line(form, message):
    with pytest.raises(ValueError, match=message):
        RunConfig.from_dict(form)


def test_print_config_and_config_round_trip_from_the_cli(tmp_path):
    flags = ["--iterations", "1", "--batch-size", "2", "--eval-rollouts", "2"]
    flags += ["--method", "dart", "--method-arg", "law=uniform", "--env-arg", "layout_seed=5"]
    printed = run_cli([DARTIL, "train", *flags, "--print-config"], cwd=tmp_path)
    assert printed.returncode == 0, printed.stderr
    form = json.loads(printed.stdout)
    assert form["method"] == {"name": "dart", "options": {"epsilon0": 0.5, "law": "uniform"}}
    assert form["env"]["options"] == {"layout_seed": 5}
    path = tmp_path / "run.json"
    path.write_text(printed.stdout)
    again = run_cli([DARTIL, "train", "--config", path, "--print-config"], cwd=tmp_path)
    assert json.loads(again.stdout) == form
    changed = run_cli([DARTIL, "train", "--config", path, "--seed", "9", "--print-config"])
    assert json.loads(changed.stdout) == {**form, "seed": 9}  # a flag beside it wins
    by_flags = run_cli([DARTIL, "train", *flags, "--out", tmp_path / "a.csv"], cwd=tmp_path)
    by_file = run_cli([DARTIL, "train", "--config", path, "--out", tmp_path / "b.csv"])
    assert by_flags.returncode == 0 and by_file.returncode == 0, by_file.stderr
    strip = lambda text: [line.split(",")[:-4] for line in text.splitlines()]  # noqa: E731
    assert strip((tmp_path / "a.csv").read_text()) == strip((tmp_path / "b.csv").read_text())


def test_the_cli_checkpoint_key_is_the_configs(tmp_path):
    """A checkpointed CLI run goes on under the same key with --config as with flags."""
    flags = ["--iterations", "1", "--batch-size", "2", "--eval-rollouts", "2"]
    checkpoint = tmp_path / "ck"
    first = run_cli([DARTIL, "train", *flags, "--checkpoint", checkpoint], cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    path = tmp_path / "run.json"
    path.write_text(run_cli([DARTIL, "train", *flags, "--print-config"]).stdout)
    again = run_cli([DARTIL, "train", "--config", path, "--checkpoint", checkpoint])
    assert again.returncode == 0, again.stderr  # (another key: "holds the checkpoint of
    other = run_cli([DARTIL, "train", *flags, "--seed", "1", "--checkpoint", checkpoint])
    assert "holds the checkpoint of another run" in other.stderr  # another run")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{", "not JSON"),
        ('{"env": 1}', "missing supervisor"),
    ],
)
def test_a_bad_config_file_is_one_line(tmp_path, text, message):
    path = tmp_path / "run.json"
    path.write_text(text)
    result = run_cli([DARTIL, "train", "--config", path])
    assert result.returncode == 2 and message in result.stderr
    assert result.stderr.count("\n") == 1
    missing = run_cli([DARTIL, "train", "--config", tmp_path / "none.json"])
    assert "--config" in missing.stderr and "cannot read it" in missing.stderr


def test_data_options_keep_their_checks():
    with pytest.raises(ValueError, match="subsample"):
        DataOptions(subsample=0)


def test_method_flags_beside_a_config_change_it(tmp_path):
    flags = ["--iterations", "1", "--batch-size", "2", "--method", "dart", "--epsilon", "0.3"]
    path = tmp_path / "run.json"
    path.write_text(run_cli([DARTIL, "train", *flags, "--print-config"]).stdout)

    def method(*more):
        printed = run_cli([DARTIL, "train", "--config", path, *more, "--print-config"])
        assert printed.returncode == 0, printed.stderr
        return json.loads(printed.stdout)["method"]

    assert method() == {"name": "dart", "options": {"epsilon0": 0.3}}
    assert method("--epsilon", "0.2") == {"name": "dart", "options": {"epsilon0": 0.2}}
    assert method("--method", "bc") == {"name": "bc", "options": {}}
    assert method("--method-arg", "law=uniform")["options"] == {"epsilon0": 0.3, "law": "uniform"}


def test_the_cli_key_of_values_json_would_change_is_the_flags_one():
    """A value JSON holds otherwise (an int key, a tuple) keys the run as parsed, as
    dartil train keyed it before configs (key_parts)."""
    from dartil.checkpoint import run_key
    from dartil.cli import build_parser, options

    argv = ["train", "--learner", "logistic", "--learner-arg", "class_weight={0: 1}"]
    argv += ["--method", "dart", "--method-arg", "law=uniform"]
    args = build_parser().parse_args(argv)
    args.learner = "logistic"
    method = options.method_of(args)
    form = options.run_form(args, options.method_params(args, "dart"))
    config = RunConfig.from_dict(form, env=GRID, supervisor=lambda o, e: o, method=method)
    assert config.key() == run_key(method=method, initial_data=None, **options.key_parts(args))


def test_replace_keeps_a_named_configs_form_where_it_can(tmp_path):
    config = RunConfig.from_dict(
        {
            "env": {"name": GRID, "options": {}},
            "supervisor": {"name": "tabular", "options": {}},
            "learner": {"name": "tree", "options": {}},
            "method": {"name": "bc", "options": {}},
            "budget": {"iterations": 1, "batch_size": 1},
            "data": {},
            "backend": {"backend": "serial"},
            "persistence": {"checkpoint": None, "save_data": None},
            "normalization": "auto",
            "seed": 0,
        }
    )
    processes = config.replace(backend="processes")
    assert processes.to_dict()["backend"]["backend"] == "processes"
    dataset = dartil.train(config).data
    with pytest.raises(ValueError, match="only a config made from names"):
        config.replace(data=DataOptions(initial_data=dataset)).to_dict()
    five = config.replace(budget=Budget(1, 1, initial_demonstrations=5))
    assert five.key() != config.key()  # (a file may set what the CLI fixes)
    with pytest.raises(ValueError, match=r"run config: budget: .*unexpected keyword"):
        RunConfig.from_dict({**config.to_dict(), "budget": {"iterations": 1, "size": 2}})


def test_a_comparisons_options_are_a_run_template_with_flat_keywords_into_its_parts():
    """CompareOptions holds the run's Budget and DataOptions; its flat keywords (any
    field of either, by name) land in them, so a new Budget or DataOptions field needs
    no change here."""
    from dartil.experiments.compare import CompareOptions
    from dartil.run_config import Budget, DataOptions

    options = CompareOptions.of(iterations=4, batch_size=5, raw_actions=True, seed=3)
    assert options.budget == Budget(4, 5, 20)
    assert options.data == DataOptions(raw_actions=True)
    assert options.seed == 3
    assert CompareOptions.of().budget == Budget(6, 20, 20)
    with pytest.raises(TypeError, match=r"unexpected comparison option.*: iteratons"):
        CompareOptions.of(iteratons=4)
    with pytest.raises(ValueError, match="initial_data and data_dir do not apply"):
        CompareOptions.of(data_dir="frames")
