"""The option groups several ``dartil`` commands share, each defined once, and what they
make: the env and its supervisor (:class:`Task`), the learner and the budget, the method,
the collection backend, the tracking, the output paths; and the argparse value types."""

from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import inspect
import sys
from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym

from dartil.backends import BACKENDS, BackendConfig
from dartil.experiments.domains import GRIDWORLD_ID
from dartil.files import atomic_write_text, check_output, is_stream, partial_path
from dartil.learners import make_learner
from dartil.methods import METHODS, Method, make_method
from dartil.tracking import TrackingConfig

# -- the argparse value types (argparse names the option in their errors) --------------


def key_value(text: str) -> tuple[str, object]:
    """``KEY=VALUE``, the value read as a Python literal where it is one, and
    ``true``/``false``/``none`` in any case (argparse names the flag in its error)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    if value.lower() in _WORDS:  # true/false/none as a shell user writes them
        return key, _WORDS[value.lower()]
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key, value


#: ``KEY=VALUE`` words read in any case (``continuous=false`` is False, not a string).
_WORDS = {"true": True, "false": False, "none": None, "null": None}


def integer_at_least(minimum: int, kind: str):
    """An argparse type: an integer >= ``minimum`` (argparse names the option)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"expected a {kind} integer, got {text!r}")
        return value

    return parse


positive = integer_at_least(1, "positive")
non_negative = integer_at_least(0, "non-negative")


def probability(text: str) -> float:
    """An argparse type: a number in [0, 1] (eps, beta; argparse names the option)."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return value


def patterns(text: str) -> list[str]:
    """``--cells``: comma-separated cell names or shell patterns."""
    parts = [part.strip() for part in text.split(",")]
    if not all(parts):
        raise argparse.ArgumentTypeError(
            f"expected comma-separated cell names or patterns (e.g. p0-m02-e001,*-e002), "
            f"got {text!r}"
        )
    return parts


def method_names(text: str) -> tuple[str, ...]:
    """``--methods``: comma-separated names of :data:`dartil.methods.METHODS`, once each."""
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    unknown = [name for name in names if name not in METHODS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"--methods must name methods of {', '.join(METHODS)}; got {text!r}"
        )
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"--methods names a method twice: {text!r}")
    return names


def add_options(parser: argparse.ArgumentParser, flag: str, help: str) -> None:
    """A repeatable ``flag KEY=VALUE`` (keyword arguments of the env, learner, ...)."""
    parser.add_argument(
        flag,
        type=key_value,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"{help} (repeatable)",
    )


# -- the method ---------------------------------------------------------------------------

#: ``--epsilon``'s default on a discrete action space (on a continuous one there is none:
#: DART takes its Gaussian form, Sigma_0 = 0, and fixed noise a ``covariance``).
EPSILON = 0.5

#: The methods' parameters of Gaussian noise (given, they take the place of eps).
_GAUSSIAN_PARAMETERS = {"covariance", "covariance0", "trace_budget", "isotropic", "random_trace"}

#: The method flags, and the parameters each sets (:func:`method_of`).
_METHOD_FLAGS = {
    "--epsilon": ("epsilon", "epsilon0"),
    "--beta": ("beta",),
    "--estimation-rollouts": ("estimation_rollouts",),
}

#: ``--method``'s help: each method in a few words.
_METHOD_HELP = (
    "the method (default: %(default)s): bc (behavior cloning), dagger (DAgger), mixture "
    "(the 50/50 mix of supervisor and learner), fixed (the supervisor with fixed noise), "
    "dart (noise set from the learner's errors), or the gated family, where the learner "
    "drives and the supervisor takes over: hg-dagger (a simulated human gate), safe-dagger "
    "(a learned safety classifier), lazy-dagger (its gate with hysteresis, noise while the "
    "supervisor acts), ensemble-dagger (an ensemble's variance) or thrifty-dagger (its "
    "novelty beside a learned risk of failing the task)"
)


def add_method(parser: argparse.ArgumentParser, default: str = "dart") -> None:
    """``--method``: one of :data:`dartil.methods.METHODS`."""
    parser.add_argument("--method", choices=tuple(METHODS), default=default, help=_METHOD_HELP)


def add_method_flags(parser: argparse.ArgumentParser) -> None:
    """The method's parameters: ``--epsilon``, ``--beta``, ``--estimation-rollouts`` and
    ``--method-arg``."""
    parser.add_argument(
        "--epsilon",
        type=probability,
        help=f"eps (fixed) or eps_0 (dart), on discrete actions; default {EPSILON}",
    )
    parser.add_argument(
        "--beta", type=probability, help="DAgger's base b of b**n, or the mixture's beta"
    )
    parser.add_argument(
        "--estimation-rollouts", type=positive, help="DART's C (default: DART's, 5)"
    )
    add_options(parser, "--method-arg", "a parameter of the method, e.g. law=uniform")


def method_of(args: argparse.Namespace, name: str | None = None, discrete: bool = True) -> Method:
    """``--method`` (or ``name``) with those of ``--epsilon``, ``--beta``,
    ``--estimation-rollouts`` that the method takes (``--epsilon`` is FixedNoise's eps and
    DART's eps_0, :data:`EPSILON` by default where the actions are ``discrete``), then the
    ``--method-arg`` s it takes (a parameter is given once: :func:`check_method_args`). A
    flag not given leaves the method's own default."""
    name = name or args.method
    return make_method(name, **method_params(args, name, discrete))


def method_params(args: argparse.Namespace, name: str, discrete: bool = True) -> dict:
    """The parameters :func:`method_of` gives the method ``name``: a ``--config`` file's
    (where it names the same method), under the flags given, under ``--method-arg``."""
    method_args = dict(args.method_arg)
    filed = getattr(args, "config_method", None) or {}
    base = dict(filed.get("options", {})) if filed.get("name") == name else {}
    given = {**base, **method_args}
    if name == "fixed" and not discrete and not {"covariance", "random_trace"} & set(given):
        raise ValueError(
            "--method fixed on a continuous action space needs its noise's covariance: give "
            "--method-arg covariance=V (a number for V I, a list for a diagonal, or a matrix), "
            "e.g. --method-arg covariance=0.1, or a random one of trace V: --method-arg "
            "random_trace=V"
        )
    gaussian = _GAUSSIAN_PARAMETERS.intersection(given)  # (asked for: no eps default)
    default = EPSILON if discrete and not gaussian else None
    flags = {
        "epsilon": args.epsilon,
        "epsilon0": args.epsilon,
        "beta": args.beta,
        "estimation_rollouts": args.estimation_rollouts,
    }
    defaults = {"epsilon": default, "epsilon0": default}
    takes = method_parameters(name)
    merged = {
        **{k: v for k, v in defaults.items() if v is not None},
        **base,
        **{k: v for k, v in flags.items() if v is not None},
        **method_args,
    }
    return {k: v for k, v in merged.items() if k in takes}


def method_parameters(name: str) -> set[str]:
    """The parameters the method ``name`` takes (DART's flat keywords included)."""
    return set(inspect.signature(METHODS[name]).parameters)


def check_method_args(args: argparse.Namespace, names: Sequence[str]) -> None:
    """Every ``--method-arg``, ``--epsilon``, ``--beta`` and ``--estimation-rollouts``
    given must be a parameter of at least one of the methods run, and each parameter is
    given once."""
    taken = set().union(*(method_parameters(name) for name in names))
    which = f"method {names[0]!r}" if len(names) == 1 else f"methods {', '.join(names)}"
    for flag, parameters in _METHOD_FLAGS.items():
        if getattr(args, flag[2:].replace("-", "_")) is None:
            continue
        if not taken.intersection(parameters):
            raise ValueError(f"{flag} does not apply to {which} (it sets {', '.join(parameters)})")
        for key, _ in args.method_arg:
            if key in parameters:
                raise ValueError(f"{flag} and --method-arg {key}=... set the same parameter")
    for key, _ in args.method_arg:
        if key not in taken:
            offered = sorted(taken)
            verb = "takes" if len(names) == 1 else "take"
            takes = f"{verb} {', '.join(offered)}" if offered else f"{verb} no parameters"
            raise ValueError(f"--method-arg {key!r}: {which} {takes}")


# -- the task: the env, its supervisor and the learner ------------------------------------


def env_maker(env_id: str, env_kwargs: dict, flag: str = "--env"):
    """A picklable maker of the Gymnasium env ``env_id``, or a ValueError naming it
    (:func:`dartil.envs.probe.registered`)."""
    from dartil.envs.probe import registered

    return registered(env_id, env_kwargs, flag)


def action_space(make_env) -> gym.Space:
    """The action space of the env ``make_env`` makes (made, read, closed)."""
    with contextlib.closing(make_env()) as env:
        return env.action_space


def is_discrete(make_env) -> bool:
    """Whether the env's action space is Discrete."""
    return isinstance(action_space(make_env), gym.spaces.Discrete)


@dataclasses.dataclass(frozen=True)
class Task:
    """What ``--env``, ``--supervisor`` and ``--learner`` name, made once."""

    env: str
    env_kwargs: dict
    make_env: object
    supervisor: object
    learner_options: tuple
    discrete: bool  # a Discrete action space (--epsilon's default applies)

    @classmethod
    def of(cls, args: argparse.Namespace) -> Task:
        from dartil.plugins import load_plugins
        from dartil.supervisors import make_supervisor

        load_plugins(args.plugin)
        env_kwargs = dict(args.env_arg)
        make_env = env_maker(args.env, env_kwargs)
        supervisor = make_supervisor(args.supervisor, make_env, **dict(args.supervisor_arg))
        learner_options = tuple(args.learner_arg)
        discrete = is_discrete(make_env)
        resolve_learner(args, discrete)
        make_learner(args.learner, **dict(learner_options))  # a bad one fails now, by name
        return cls(args.env, env_kwargs, make_env, supervisor, learner_options, discrete)

    def learner(self, args: argparse.Namespace):
        return make_learner(args.learner, **dict(self.learner_options))


#: ``--learner``'s default by the action space: LinearSVC (the paper's) for a discrete
#: one, scikit-learn's MLPRegressor (64, 64) for a continuous one (no extra needed).
DEFAULT_LEARNERS = {True: "linear-svc", False: "mlp"}


def resolve_learner(args: argparse.Namespace, discrete: bool) -> None:
    """``--learner`` left out: the default for the env's action space."""
    if args.learner is None:
        args.learner = DEFAULT_LEARNERS[discrete]


def add_task(parser: argparse.ArgumentParser) -> None:
    """The env, its supervisor, the method's parameters and the plugins (train and
    compare)."""
    parser.add_argument(
        "--env", default=GRIDWORLD_ID, help=f"a Gymnasium id (default {GRIDWORLD_ID})"
    )
    add_options(parser, "--env-arg", "a keyword argument of the env, e.g. layout_seed=3")
    parser.add_argument(
        "--supervisor",
        default="tabular",
        help="a built-in name (tabular: the optimal policy of an exact model; planner: the "
        "driving planner; heuristic: LunarLander's; expert: the MuJoCo expert dartil ships "
        "for the env, or --supervisor-arg path=DIR; keyboard: you) or an import string "
        "package.module:object (a supervisor, a class, or a function f(observations, envs)); "
        "default tabular",
    )
    add_options(parser, "--supervisor-arg", "a keyword argument of the supervisor's class")
    parser.add_argument(
        "--plugin",
        action="append",
        default=[],
        metavar="MODULE",
        help="import this module first (it may register envs and supervisors; repeatable)",
    )
    add_method_flags(parser)


def check_clip(args: argparse.Namespace, discrete: bool) -> None:
    """``--clip-supervisor`` applies to continuous actions only."""
    for flag, given in (
        ("--clip-supervisor", args.clip_supervisor),
        ("--raw-actions", args.raw_actions),
    ):
        if given and discrete:
            raise ValueError(
                f"{flag} applies to continuous actions; --env {args.env} has discrete ones"
            )


def add_normalization(parser: argparse.ArgumentParser, what: str) -> None:
    """``--normalization``: train's rules (:data:`dartil.run_config.NORMALIZATIONS`)."""
    from dartil.run_config import NORMALIZATIONS

    parser.add_argument(
        "--normalization",
        choices=NORMALIZATIONS,
        default="auto",
        help=f"{what}: R/R_sup, (R-R_rand)/(R_sup-R_rand), or auto (the first where R_sup > 0)",
    )


# -- the budget, and the runs' keys -------------------------------------------------------


def add_budget(parser: argparse.ArgumentParser) -> None:
    """The options of every command that trains: the budget, the learner, the seed, the
    normalisation, then the task, the collection and the tracking."""
    parser.add_argument(
        "--iterations",
        type=positive,
        default=6,
        help="N, the batches after the initial demonstration: a run has N + 1 iterations, "
        "0 to N (default 6)",
    )
    parser.add_argument("--batch-size", type=positive, default=20, help="M (default 20)")
    parser.add_argument(
        "--eval-rollouts", type=positive, default=20, help="learner rollouts per evaluation"
    )
    parser.add_argument(
        "--evaluate-every",
        type=positive,
        metavar="K",
        help="evaluate (and record) the learner every K iterations and at the last; between "
        "them it is fitted only where the method needs one to collect (BC and fixed noise "
        "never, DART at its updates; default: every iteration)",
    )
    parser.set_defaults(evaluate_at=None)  # (a --config file's budget.evaluate_at)
    parser.add_argument(
        "--supervisor-rollouts",
        type=non_negative,
        default=0,
        metavar="K",
        help="hold out K noise-free supervisor rollouts; each iteration then records the "
        "learner's loss on them (supervisor_loss_rate: its loss on the supervisor's "
        "distribution, beside J / T on its own; default 0: none)",
    )
    parser.add_argument(
        "--learner",
        default=None,
        help="a built-in name (discrete actions: linear-svc, tree, logistic, cnn; continuous: "
        "torch-mlp, mlp, ridge) or an import string package.module:Estimator (default: "
        "linear-svc for discrete actions, mlp for continuous ones)",
    )
    add_options(parser, "--learner-arg", "a keyword argument of the learner")
    parser.add_argument("--seed", type=non_negative, default=0, help="root seed (default 0)")
    add_normalization(parser, "normalised reward")
    parser.add_argument(
        "--clip-supervisor",
        action="store_true",
        help="clip a continuous supervisor's actions to the action space's bounds (else an "
        "action outside them is an error)",
    )
    parser.add_argument(
        "--raw-actions",
        action="store_true",
        help="the authors' MuJoCo convention: the supervisor's raw (unclipped) action is "
        "the label, the noise is added to it, and only what reaches the env is clamped to "
        "the bounds (as the learner's action is)",
    )
    add_task(parser)
    add_collection(parser)
    add_tracking(parser)


#: What names a run's env, supervisor and learner on the command line.
_RUN_ARGUMENTS = ("env", "env_arg", "supervisor", "supervisor_arg", "learner", "learner_arg")


def key_parts(args: argparse.Namespace) -> dict:
    """What a run's key (:func:`dartil.checkpoint.run_key`) takes from the command line
    beside its method: the budget, the seed, the loop's options and
    :data:`_RUN_ARGUMENTS`, KEY=VALUE options sorted by key (their order on the command
    line changes nothing)."""
    named = {
        name: sorted(value, key=lambda pair: pair[0]) if name.endswith("_arg") else value
        for name, value in ((name, getattr(args, name)) for name in _RUN_ARGUMENTS)
    }
    return {
        "iterations": args.iterations,
        "batch_size": args.batch_size,
        "eval_rollouts": args.eval_rollouts,
        "seed": args.seed,
        "normalization": args.normalization,
        **named,
        **({"clip_supervisor": True} if args.clip_supervisor else {}),
        **({"raw_actions": True} if args.raw_actions else {}),
    }


# -- a run's config file (dartil.run_config's JSON form) ------------------------------------


def add_config(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and ``--print-config``."""
    group = parser.add_argument_group("the run as a file")
    group.add_argument(
        "--config",
        metavar="FILE",
        help="take the run from this JSON file (--print-config's); flags given beside it change it",
    )
    group.add_argument(
        "--print-config",
        action="store_true",
        help="print the run as JSON (what --config reads) and exit without running it",
    )
    parser.set_defaults(_parser=parser)


def run_form(args: argparse.Namespace, params: dict) -> dict:
    """The run the command line names, in :class:`dartil.run_config.RunConfig`'s JSON
    form (``params``: the method's, :func:`method_params`), its values as parsed (the
    run's key is made of them; :func:`json_form` writes it)."""
    form = {
        "env": {"name": args.env, "options": dict(args.env_arg)},
        "supervisor": {"name": args.supervisor, "options": dict(args.supervisor_arg)},
        "learner": {"name": args.learner, "options": dict(args.learner_arg)},
        "method": {"name": args.method, "options": params},
        "budget": {
            "iterations": args.iterations,
            "batch_size": args.batch_size,
            "eval_rollouts": args.eval_rollouts,
            "initial_demonstrations": 1,
            "has_initial_data": args.initial_data is not None,
            "evaluate_at": evaluate_at(args),
            "supervisor_rollouts": args.supervisor_rollouts,
        },
        "data": {
            "data_dir": args.data_dir,
            "clip_supervisor": args.clip_supervisor,
            "tabulate": True,
            "subsample": None,
            "raw_actions": args.raw_actions,
            "initial_data": args.initial_data,
        },
        "backend": {
            "backend": args.backend,
            "workers": args.workers,
            "address": args.address,
            "chunks_per_worker": args.chunks_per_worker,
        },
        "persistence": {"checkpoint": args.checkpoint, "save_data": args.save_data},
        "normalization": args.normalization,
        "seed": args.seed,
    }
    return form


def json_form(form: dict) -> str:
    """``form`` as JSON text (``--print-config``), or a ValueError naming a value JSON
    cannot hold; a warning where JSON changes one (a tuple becomes a list, an int key a
    string): a run from the file then has another key than the flags' run."""
    import json
    import warnings

    try:
        text = json.dumps(form, indent=2)
    except (TypeError, ValueError) as error:
        raise ValueError(f"--print-config: the run holds a value JSON cannot: {error}") from None
    if json.loads(text) != form:
        warnings.warn(
            "JSON holds some of the run's values otherwise (a tuple as a list, an int key as "
            "a string): a run from this file is keyed apart from the flags' run",
            RuntimeWarning,
            stacklevel=2,
        )
    return text


def evaluate_at(args: argparse.Namespace) -> list[int] | None:
    """The iterations to evaluate: ``--evaluate-every K``'s (K, 2K, ... and N), else a
    config file's ``evaluate_at``, else None (every iteration)."""
    if args.evaluate_every is None:  # (a file's, within this --iterations)
        chosen = args.evaluate_at
        return None if chosen is None else [n for n in chosen if n <= args.iterations]
    every = range(args.evaluate_every, args.iterations + 1, args.evaluate_every)
    return sorted({*every, args.iterations})


#: Where each part of a config file goes on the command line: (part, field) -> option.
_CONFIG_FLAGS = {
    ("budget", "evaluate_at"): "evaluate_at",
    ("budget", "supervisor_rollouts"): "supervisor_rollouts",
    ("budget", "iterations"): "iterations",
    ("budget", "batch_size"): "batch_size",
    ("budget", "eval_rollouts"): "eval_rollouts",
    ("data", "data_dir"): "data_dir",
    ("data", "clip_supervisor"): "clip_supervisor",
    ("data", "raw_actions"): "raw_actions",
    ("data", "initial_data"): "initial_data",
    ("backend", "backend"): "backend",
    ("backend", "workers"): "workers",
    ("backend", "address"): "address",
    ("backend", "chunks_per_worker"): "chunks_per_worker",
    ("persistence", "checkpoint"): "checkpoint",
    ("persistence", "save_data"): "save_data",
}
#: What a config file may hold that has no flag, with the only value the command takes.
_FIXED = {
    ("budget", "initial_demonstrations"): 1,
    ("data", "tabulate"): True,
    ("data", "subsample"): None,
}


def config_defaults(path: str) -> dict:
    """The command line's defaults that the config file ``path`` gives (flags given beside
    it override them); a ValueError naming the file and what is wrong in it."""
    import json

    from dartil.run_config import checked_form

    try:
        form = checked_form(json.loads(Path(path).read_text()))
    except OSError as error:
        raise ValueError(f"--config {path}: cannot read it ({error.strerror})") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"--config {path}: not JSON ({error})") from None
    except ValueError as error:
        raise ValueError(f"--config {path}: {error}") from None
    defaults = {"normalization": form["normalization"], "seed": form["seed"]}
    for part in ("env", "supervisor", "learner"):
        defaults[part] = form[part]["name"]
        defaults[f"{part}_arg"] = list(form[part]["options"].items())
    # The method's options apply where --method names the file's method; flags override.
    defaults["method"] = form["method"]["name"]
    defaults["config_method"] = form["method"]
    for part in ("budget", "data", "backend", "persistence"):
        for name, value in form[part].items():
            if (part, name) in _CONFIG_FLAGS:
                defaults[_CONFIG_FLAGS[part, name]] = value
            elif (part, name) in _FIXED and value != _FIXED[part, name]:
                raise ValueError(
                    f"--config {path}: {part}.{name} = {value!r}; the command line runs "
                    f"{_FIXED[part, name]!r} (dartil.train in Python takes any)"
                )
            elif (part, name) not in _FIXED and name != "has_initial_data":
                raise ValueError(f"--config {path}: {part} has no field {name!r}")
    return defaults


def with_config(args: argparse.Namespace, argv) -> argparse.Namespace:
    """``args`` again with ``--config``'s file as the command's defaults: what the file
    says, changed by the flags given beside it."""
    parser = args._parser
    parser.set_defaults(**config_defaults(args.config))
    argv = list(sys.argv[1:] if argv is None else argv)
    at = argv.index(args.command)  # (before it, only the top level's --debug, --version)
    again = parser.parse_args(argv[at + 1 :])
    again.command, again.debug, again.version = args.command, args.debug, args.version
    return again


# -- collection and tracking --------------------------------------------------------------


def add_collection(parser: argparse.ArgumentParser) -> None:
    """The flags of every command that collects rollouts."""
    group = parser.add_argument_group("collection (never changes the results)")
    group.add_argument(
        "--backend",
        choices=tuple(BACKENDS),
        default="serial",
        help="where rollouts run (default serial)",
    )
    group.add_argument("--workers", type=positive, help="worker processes or Ray actors")
    group.add_argument(
        "--address", help="with --backend ray: 'auto' or ray://host:port (default: a local Ray)"
    )
    group.add_argument(
        "--chunks-per-worker",
        type=positive,
        default=1,
        help="deal each batch as up to N chunks per worker, of about 0.1 s each, that free "
        "workers take in turns (default 1: one equal share each); pays where episodes are "
        "long and vary in length, costs where steps are cheap",
    )


def backend_config(args: argparse.Namespace) -> BackendConfig:
    """The backend the flags name; a flag the chosen backend ignores is refused by name."""
    if args.backend == "serial" and args.workers not in (None, 1):
        raise ValueError(
            f"--workers {args.workers} applies to --backend processes or ray (serial "
            "collects in this process)"
        )
    if args.address is not None and args.backend != "ray":
        raise ValueError(f"--address {args.address} applies to --backend ray only")
    if args.chunks_per_worker > 1 and args.backend == "serial":
        raise ValueError(
            f"--chunks-per-worker {args.chunks_per_worker} applies to --backend processes "
            "or ray (serial runs one batch)"
        )
    return BackendConfig(args.backend, args.workers, args.address, args.chunks_per_worker)


def add_tracking(parser: argparse.ArgumentParser) -> None:
    """The flags of every command that trains: where to watch the runs."""
    group = parser.add_argument_group("tracking (never changes the results)")
    group.add_argument(
        "--tensorboard", metavar="DIR", help="write TensorBoard scalars of each run under DIR"
    )
    group.add_argument(
        "--wandb", action="store_true", help="log each run to Weights & Biases, offline"
    )
    group.add_argument(
        "--wandb-dir", metavar="DIR", help="where offline W&B runs go (default ./wandb)"
    )


def tracking_config(args: argparse.Namespace) -> TrackingConfig:
    """The trackers the flags name."""
    if args.wandb_dir is not None and not args.wandb:
        raise ValueError(f"--wandb-dir {args.wandb_dir} applies with --wandb (offline W&B runs)")
    return TrackingConfig(tensorboard=args.tensorboard, wandb=args.wandb, wandb_dir=args.wandb_dir)


# -- output paths -------------------------------------------------------------------------

#: The tracking options' directories, checked for every command (:func:`check_paths`).
_TRACKING_DIRECTORIES = ("tensorboard", "wandb_dir")
#: What commands read, by option: a file that must exist.
_INPUTS = ("initial_data", "script")


def check_paths(args: argparse.Namespace, outputs: dict[str, str]) -> None:
    """Refuse, before any work, an output the command could not write at its end (a
    missing or unwritable directory, a directory where a file goes, a file where a
    directory goes) or an input file that is not one; the error names the option.

    ``outputs``: what the command writes, by option: a "file" or a "directory"."""
    outputs = dict(outputs)
    outputs.update({name: "directory" for name in _TRACKING_DIRECTORIES})
    for name, kind in outputs.items():
        value = getattr(args, name, None)
        if value == "":  # (an unset shell variable: the run would keep nothing)
            raise ValueError(f"--{name.replace('_', '-')} is empty; give a {kind} name")
        if value and isinstance(value, str):
            check_output(f"--{name.replace('_', '-')}", Path(value), kind)
    for name in _INPUTS:
        value = getattr(args, name, None)
        if isinstance(value, str) and not Path(value).is_file():
            flag = f"--{name.replace('_', '-')}"
            missing = "does not exist" if not Path(value).exists() else "is not a file"
            raise ValueError(f"{flag} {value!r} {missing}")


def write_output(path: str, text: str) -> None:
    """Write a command's text output: atomically to a file (through a symbolic link, to
    its target), straight to a device or a pipe (``/dev/stdout``)."""
    if is_stream(Path(path)):
        with open(path, "w", encoding="utf-8") as stream:
            stream.write(text)
    else:
        atomic_write_text(Path(path).resolve(), text)


@contextlib.contextmanager
def kept(args: argparse.Namespace, finished: list, total: int, what: str, csv):
    """On an interrupt or an error, write what was ``finished`` (of ``total`` ``what``:
    a train's iterations, a comparison's runs) to ``--out`` as ``csv(finished)``, and say
    so on stderr, before the command's one-line stop."""
    from dartil.interrupts import Interrupted, notes

    try:
        yield
    except (Interrupted, Exception) as stop:
        for note in notes(stop):  # (what the run kept itself: --save-data's data)
            print(f"dartil: {note}", file=sys.stderr)
        if not finished and not isinstance(stop, Interrupted):
            raise  # (an error before the first one ended: nothing else to keep)
        done = f"{len(finished)} of {total} {what} were finished"
        if finished and args.out:
            out = partial_path(args.out)
            try:
                write_output(out, csv(finished))
                done += f"; their table is in {out}"
            except OSError as error:  # (the stop's own error comes next, not this one)
                done += f"; writing their table to {out} failed ({error})"
        checkpoint = args.checkpoint  # (train's and compare's)
        if checkpoint is None:
            done += " (--checkpoint DIR keeps a run's state, so that a rerun goes on)"
        elif checkpoint and any(Path(checkpoint).rglob("checkpoint.json")):
            done += f"; the same command goes on from the state in {checkpoint}"
        print(f"dartil: {done}", file=sys.stderr)
        raise
