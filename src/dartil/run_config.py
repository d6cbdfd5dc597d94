"""One object describes a run: :class:`RunConfig`, what :func:`dartil.train` runs.

A run is its env, its supervisor, its learner and its method, then how much it collects
(:class:`Budget`), how it treats its data (:class:`DataOptions`), where its rollouts run
(:class:`dartil.backends.BackendConfig`), what it writes as it goes
(:class:`Persistence`), the normalisation of its reward and its seed. The config checks
itself when made (a one-line error naming the part), names the run
(:meth:`RunConfig.key`: a checkpoint's key) and says what trackers log
(:meth:`RunConfig.tracked_config`).

A config whose parts are named (a Gymnasium id, a supervisor, learner and method of
dartil's registries, with their options) has a JSON form: :meth:`RunConfig.from_dict`
makes the parts from their names, :meth:`RunConfig.to_dict` gives the names back, and
``dartil train --print-config`` / ``--config run.json`` write and read it. A config made
of objects (a supervisor instance, a learner estimator) runs all the same; it has no
JSON form.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from dartil.backends import Backend, BackendConfig
from dartil.checkpoint import Checkpoint, run_key
from dartil.data import Dataset
from dartil.envs.probe import RegisteredEnv, make_env_factory, registered
from dartil.files import check_output
from dartil.learners import check_learner
from dartil.methods import Method
from dartil.reprs import stable_repr
from dartil.supervisors import Supervisor, _CallableSupervisor, as_supervisor
from dartil.validation import count, positive_int

__all__ = ["NORMALIZATIONS", "Budget", "DataOptions", "Persistence", "RunConfig"]


#: How the normalised reward is computed: ``"supervisor"`` R / R_sup (the paper's),
#: ``"random"`` (R - R_random) / (R_sup - R_random), ``"auto"`` the first where
#: R_sup > 0, else the second.
NORMALIZATIONS = ("auto", "supervisor", "random")


@dataclass(frozen=True)
class Budget:
    """How much a run collects: N, M, the evaluations, and iteration 0's demonstrations.

    ``evaluate_at``: the iterations whose fitted learner is evaluated and recorded (the
    last, N, always is); None (the default) evaluates every iteration. Between them the
    loop fits only where the method needs a learner to collect
    (:meth:`dartil.methods.Method.needs_fit_after`): BC and fixed noise never, DART at
    its noise updates, DAgger every iteration. A learner that warm-starts from the last
    fit (the CNN's ``warm_start``) then starts from the last fit made."""

    iterations: int
    batch_size: int
    eval_rollouts: int = 20
    initial_demonstrations: int = 1
    #: Whether iteration 0 may collect nothing (it starts from given data).
    has_initial_data: bool = False
    #: (left out of the repr, so that a run without it keeps its key)
    evaluate_at: tuple[int, ...] | None = field(default=None, repr=False)
    #: Noise-free supervisor rollouts held out once per run, on which each record's
    #: ``supervisor_loss_rate`` is the learner's J / T: its loss on the supervisor's
    #: distribution (0: none, the default; the paper's E_{theta*} J of Thm. 4.1).
    supervisor_rollouts: int = field(default=0, repr=False)

    def __post_init__(self) -> None:
        for name in ("iterations", "batch_size", "eval_rollouts"):
            positive_int(name, getattr(self, name))
        if self.has_initial_data:
            count("initial_demonstrations", self.initial_demonstrations, minimum=0)
        else:
            positive_int("initial_demonstrations", self.initial_demonstrations)
        if self.evaluate_at is not None:
            object.__setattr__(self, "evaluate_at", self._checked(self.evaluate_at))
        count("supervisor_rollouts", self.supervisor_rollouts, minimum=0)

    def _checked(self, chosen) -> tuple[int, ...]:
        if isinstance(chosen, str | int) or not hasattr(chosen, "__iter__"):
            raise TypeError(f"evaluate_at must be a list of iterations, got {chosen!r}")
        values = list(chosen)
        bad = [v for v in values if isinstance(v, bool) or not isinstance(v, int)]
        bad += [v for v in values if v not in bad and not 0 <= v <= self.iterations]
        if bad:
            raise ValueError(
                f"evaluate_at must hold iterations 0 to N = {self.iterations}, got {bad[0]!r}"
            )
        return tuple(sorted({*values, self.iterations}))

    def evaluates(self, iteration: int) -> bool:
        """Whether ``iteration``'s learner is evaluated (and leaves a record)."""
        return self.evaluate_at is None or iteration in self.evaluate_at

    @property
    def records(self) -> int:
        """The records a whole run leaves: N + 1, or those of ``evaluate_at``."""
        return self.iterations + 1 if self.evaluate_at is None else len(self.evaluate_at)

    def rollouts(self, iteration: int) -> int:
        """The training rollouts of ``iteration``: the demonstrations at 0, else M."""
        return self.initial_demonstrations if iteration == 0 else self.batch_size


def _check_arguments(method, learner, normalization: str) -> None:
    """The method, learner and normalisation rule are of the kinds train takes."""
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
    if not isinstance(method, Method):
        raise TypeError(
            f"method must be a dartil method (BehaviorCloning(), DAgger(), Mixture(), "
            f"FixedNoise(eps), DART()), got {method!r}"
        )
    check_learner(learner)


@dataclass(frozen=True)
class DataOptions:
    """How a run treats its data (:func:`dartil.train`'s keywords of the same names).

    Attributes:
        initial_data: a :class:`dartil.data.Dataset` the aggregate starts with.
        data_dir: where the aggregate's frames go (files, read back row by row).
        clip_supervisor: clip a continuous supervisor's actions to the bounds.
        tabulate: ask a learner on a small finite observation space once per observation.
        subsample: keep every k-th step of each training rollout; the rest are held out.
        raw_actions: the authors' MuJoCo convention: raw labels, the clamp last.
    """

    initial_data: Dataset | None = None
    data_dir: str | os.PathLike | None = None
    clip_supervisor: bool = False
    tabulate: bool = True
    subsample: int | None = None
    raw_actions: bool = False

    def __post_init__(self) -> None:
        if self.initial_data is not None and not isinstance(self.initial_data, Dataset):
            raise TypeError(
                f"initial_data must be a dartil.Dataset, got {type(self.initial_data)!r}"
            )
        if self.subsample is not None:
            object.__setattr__(self, "subsample", positive_int("subsample", self.subsample))
        object.__setattr__(self, "clip_supervisor", bool(self.clip_supervisor))
        object.__setattr__(self, "tabulate", bool(self.tabulate))
        object.__setattr__(self, "raw_actions", bool(self.raw_actions))

    @property
    def resolved_dir(self) -> str | None:
        """``data_dir`` as an absolute path (what a checkpoint records), or None."""
        return None if self.data_dir is None else str(Path(self.data_dir).resolve())


@dataclass(frozen=True)
class Persistence:
    """What a run writes as it goes (:func:`dartil.train`'s keywords of the same names).

    Attributes:
        checkpoint: a directory (or :class:`dartil.checkpoint.Checkpoint`) for the loop's
            state after every iteration.
        save_data: a file for the aggregate dataset, at the end and on an early stop.
    """

    checkpoint: str | os.PathLike | Checkpoint | None = None
    save_data: str | os.PathLike | None = None

    def __post_init__(self) -> None:
        if self.save_data is not None:  # (refused before any work if it could not be written)
            check_output("save_data", Path(self.save_data), "file")

    def checkpoint_of(self, key: str) -> Checkpoint | None:
        """The checkpoint, keyed by the run's ``key`` where given as a directory."""
        if self.checkpoint is None or isinstance(self.checkpoint, Checkpoint):
            return self.checkpoint
        return Checkpoint(self.checkpoint, key)


def describe(maker) -> str:
    """A stable name of an env (an id, a ``functools.partial`` or a callable) or of a
    supervisor's function, for a checkpoint's key: no object addresses. A function that
    its module and name do not tell apart (a lambda, one defined inside another) carries
    a digest of its code and of the values it closes over, not of where its lines are
    (two lambdas are two names); a module's own function is named by its name alone
    (``gymnasium.make`` stays itself across upgrades), its contents the caller's to keep."""
    if isinstance(maker, str):
        return maker
    if isinstance(maker, RegisteredEnv):
        return maker.describe()
    if isinstance(maker, functools.partial):
        keywords = sorted(maker.keywords.items())
        return f"{describe(maker.func)}{maker.args!r}{keywords!r}"
    name = getattr(maker, "__qualname__", type(maker).__qualname__)
    code = getattr(maker, "__code__", None)
    body = ""
    if code is not None and "<" in name:  # (<lambda>, <locals>)
        cells = [_contents(cell) for cell in maker.__closure__ or ()]
        bound = stable_repr((cells, maker.__defaults__, maker.__kwdefaults__))
        body = f"#{hashlib.sha256((_code_digest(code) + bound).encode()).hexdigest()[:12]}"
    return f"{getattr(maker, '__module__', '')}.{name}{body}"


def _contents(cell):
    try:
        return cell.cell_contents
    except ValueError:  # (a cell not yet bound)
        return None


def _code_digest(code) -> str:
    """A digest of a code object's instructions, names and constants (nested functions'
    code included), not of its file or line numbers."""
    digest = hashlib.sha256(code.co_code)
    digest.update(repr((code.co_names, code.co_varnames)).encode())
    for constant in code.co_consts:
        is_code = hasattr(constant, "co_code")
        digest.update((_code_digest(constant) if is_code else stable_repr(constant)).encode())
    return digest.hexdigest()


def describe_supervisor(supervisor: Supervisor) -> str:
    """A supervisor for a checkpoint's key: a plain function's own name and code (see
    :func:`describe`), else the class (its contents are the caller's to keep)."""
    if isinstance(supervisor, _CallableSupervisor):
        return describe(supervisor.function)
    return describe(type(supervisor))


def _parameters(learner) -> Any:
    """A learner as its class and all its parameters (nested ones too), for a key."""
    if hasattr(learner, "get_params"):
        return (describe(type(learner)), sorted(learner.get_params(deep=True).items()))
    return learner


#: The parts of a config file, in its order (:meth:`RunConfig.to_dict`).
CONFIG_PARTS = (
    "env",
    "supervisor",
    "learner",
    "method",
    "budget",
    "data",
    "backend",
    "persistence",
    "normalization",
    "seed",
)
#: The named parts: each ``{"name": ..., "options": {...}}`` (the env's name its id).
_NAMED = ("env", "supervisor", "learner", "method")


@dataclass(frozen=True)
class RunConfig:
    """Everything that makes a run, checked when made.

    Attributes:
        env: a Gymnasium id or a zero-argument callable making the env.
        supervisor: an object with ``act(observations, envs)`` or such a callable.
        learner: a scikit-learn style estimator (a fresh clone is fit each iteration).
        method: a :class:`dartil.methods.Method`.
        budget: N, M, the evaluations and iteration 0's demonstrations.
        data: the initial data, where frames go, the action conventions, subsampling.
        backend: where rollouts run (a name, a :class:`BackendConfig` or a Backend).
        persistence: the checkpoint and the dataset file.
        normalization: ``"auto"``, ``"supervisor"`` or ``"random"`` (:data:`NORMALIZATIONS`).
        seed: the root seed.
        progress: show a progress bar over the iterations.
        names: the config's JSON form where its parts were named
            (:meth:`from_dict`); None for a config of objects.
    """

    env: str | Callable[[], Any]
    supervisor: Any
    learner: Any
    method: Method
    budget: Budget
    data: DataOptions = field(default_factory=lambda: DataOptions())
    backend: str | BackendConfig | Backend = "serial"
    persistence: Persistence = field(default_factory=lambda: Persistence())
    normalization: str = "auto"
    seed: int = 0
    progress: bool = False
    names: dict | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        make_env_factory(self.env)  # (a TypeError naming a bad env)
        object.__setattr__(self, "supervisor", as_supervisor(self.supervisor))
        for name, kind in (
            ("budget", Budget),
            ("data", DataOptions),
            ("persistence", Persistence),
        ):
            if not isinstance(getattr(self, name), kind):
                raise TypeError(
                    f"{name} must be a dartil {kind.__name__}, got {getattr(self, name)!r}"
                )
        if not isinstance(self.backend, str | BackendConfig | Backend):
            raise TypeError(
                f"backend must be a name, a BackendConfig or a Backend, got {self.backend!r}"
            )
        object.__setattr__(self, "seed", count("seed", self.seed, minimum=0))
        _check_arguments(self.method, self.learner, self.normalization)

    # -- identity ----------------------------------------------------------------------
    def key(self) -> str:
        """The run's identity, of everything its results depend on: a checkpoint's key.

        A named config is keyed by its names, as ``dartil train`` keyed its runs before
        configs existed; one of objects by their classes, parameters and code
        (:func:`describe`), as :func:`dartil.train` did: a checkpoint written by either
        is this config's run now."""
        if self.names is not None:
            return self._named_key()
        initial = self.data.initial_data
        return run_key(
            env=describe(self.env),
            supervisor=describe_supervisor(self.supervisor),
            method=self.method,
            learner=_parameters(self.learner),
            budget=self.budget,
            seed=self.seed,
            clip_supervisor=self.data.clip_supervisor,
            tabulate=self.data.tabulate,
            normalization=self.normalization,
            initial_data=None if initial is None else initial.digest(),
            **self._later_options(),
        )

    def _named_key(self) -> str:
        names, initial = self.names, self.data.initial_data
        pairs = {
            f"{part}_arg": sorted(names[part]["options"].items(), key=lambda pair: pair[0])
            for part in ("env", "supervisor", "learner")
        }
        return run_key(
            method=self.method,
            initial_data=None if initial is None else initial.digest(),
            iterations=self.budget.iterations,
            batch_size=self.budget.batch_size,
            eval_rollouts=self.budget.eval_rollouts,
            seed=self.seed,
            normalization=self.normalization,
            env=names["env"]["name"],
            supervisor=names["supervisor"]["name"],
            learner=names["learner"]["name"],
            **pairs,
            **({"clip_supervisor": True} if self.data.clip_supervisor else {}),
            # (options the command line fixes, keyed where a config file sets them)
            **(
                {"initial_demonstrations": n}
                if (n := self.budget.initial_demonstrations) != 1
                else {}
            ),
            **({"tabulate": False} if not self.data.tabulate else {}),
            **self._later_options(),
        )

    def _later_options(self) -> dict:
        """The options added since keys were first made, only where set (a run without
        them keeps its key)."""
        later = {}
        if self.data.subsample is not None:
            later["subsample"] = self.data.subsample
        if self.data.raw_actions:
            later["raw_actions"] = True
        if self.budget.evaluate_at is not None:
            later["evaluate_at"] = list(self.budget.evaluate_at)
        if self.budget.supervisor_rollouts:
            later["supervisor_rollouts"] = self.budget.supervisor_rollouts
        return later

    def tracked_config(self) -> dict:
        """What a tracker (W&B's config, TensorBoard's text) shows of the run: flat
        names and values."""
        if self.names is not None:
            parts = {part: self.names[part]["name"] for part in _NAMED}
            for part in _NAMED:
                parts.update({f"{part}.{k}": v for k, v in self.names[part]["options"].items()})
        else:
            parts = {
                "env": describe(self.env),
                "supervisor": describe_supervisor(self.supervisor),
                "learner": type(self.learner).__name__,
            }
        return {
            **parts,
            "method": self.method.name,
            **asdict(self.budget),
            "normalization": self.normalization,
            "clip_supervisor": self.data.clip_supervisor,
            "raw_actions": self.data.raw_actions,
            **({"subsample": self.data.subsample} if self.data.subsample else {}),
            "seed": self.seed,
        }

    def about(self) -> dict:
        """What a saved policy's card records of the run (:meth:`dartil.train.Run.save`)."""
        return {
            "env": describe(self.env),
            "supervisor": describe_supervisor(self.supervisor),
            "options": {
                **asdict(self.budget),
                "clip_supervisor": self.data.clip_supervisor,
                **({"raw_actions": True} if self.data.raw_actions else {}),
            },
        }

    # -- the JSON form -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, form: dict, **objects: Any) -> RunConfig:
        """The config a JSON form describes (:meth:`to_dict`'s), its parts made from
        their names: the env by its Gymnasium id, the supervisor, learner and method from
        dartil's registries (:func:`dartil.supervisors.make_supervisor`,
        :func:`dartil.learners.make_learner`, :func:`dartil.methods.make_method`).
        ``objects`` gives parts made already (the CLI's), by name, instead. A missing or
        unknown part is a ValueError naming it."""
        data = checked_form(form)
        made = dict(objects)
        env = made.get("env") or registered(data["env"]["name"], data["env"]["options"], "env")
        if "supervisor" not in made:
            from dartil.supervisors import make_supervisor

            supervisor = data["supervisor"]
            made["supervisor"] = make_supervisor(supervisor["name"], env, **supervisor["options"])
        if "learner" not in made:
            from dartil.learners import make_learner

            made["learner"] = make_learner(data["learner"]["name"], **data["learner"]["options"])
        if "method" not in made:
            from dartil.methods import make_method

            made["method"] = make_method(data["method"]["name"], **data["method"]["options"])
        parts = {
            "budget": lambda: Budget(**data["budget"]),
            "data": lambda: made.get("data") or _data_options(data["data"]),
            "backend": lambda: BackendConfig(**data["backend"]),
            "persistence": lambda: Persistence(**data["persistence"]),
        }
        for name, make in parts.items():
            try:
                made[name] = make()
            except TypeError as error:  # (a field it does not have, a value of a bad type)
                raise ValueError(f"run config: {name}: {error}") from None
        return cls(
            env=env,
            supervisor=made["supervisor"],
            learner=made["learner"],
            method=made["method"],
            budget=made["budget"],
            data=made["data"],
            backend=made["backend"],
            persistence=made["persistence"],
            normalization=data["normalization"],
            seed=data["seed"],
            progress=bool(made.get("progress", False)),
            names=data,
        )

    def to_dict(self) -> dict:
        """The config's JSON form (what :meth:`from_dict` reads): only a config whose
        parts were named has one."""
        if self.names is None:
            raise ValueError(
                "this RunConfig was made of objects (a supervisor, learner or env given as "
                "an object): only a config made from names (RunConfig.from_dict, dartil "
                "train) has a JSON form"
            )
        return checked_form(self.names)

    def replace(self, **changes: Any) -> RunConfig:
        """This config with ``changes`` (checked again); its JSON form, where it has one,
        follows the budget, data, backend, persistence, normalisation and seed."""
        if isinstance(changes.get("backend"), str):
            changes["backend"] = BackendConfig(changes["backend"])
        config = dataclasses.replace(self, **changes)
        unnamed = (  # (what a JSON form cannot hold: objects, another dataset)
            set(changes) & set(_NAMED)
            or isinstance(config.backend, Backend)
            or isinstance(config.persistence.checkpoint, Checkpoint)
            or ("data" in changes and config.data.initial_data is not self.data.initial_data)
        )
        if self.names is None or unnamed:
            return dataclasses.replace(config, names=None)
        names = dict(self.names)
        for name in set(changes) & {"budget", "backend", "persistence"}:
            names[name] = _plain(asdict(getattr(config, name)))
        if "data" in changes:
            names["data"] = _data_form(config.data, self.names["data"].get("initial_data"))
        for name in set(changes) & {"normalization", "seed"}:
            names[name] = changes[name]
        return dataclasses.replace(config, names=names)


def _plain(values: dict) -> dict:
    """A dataclass's fields as JSON values (paths as strings)."""
    return {k: os.fspath(v) if isinstance(v, os.PathLike) else v for k, v in values.items()}


def _data_form(data: DataOptions, initial_path: str | None) -> dict:
    """DataOptions' JSON form: the initial data by its file's path."""
    form = _plain({k: v for k, v in asdict(data).items() if k != "initial_data"})
    return {**form, "initial_data": initial_path}


def _data_options(form: dict) -> DataOptions:
    """DataOptions from their JSON form, the initial data read from its file."""
    form = dict(form)
    path = form.pop("initial_data", None)
    initial = None if path is None else Dataset.load(path)
    return DataOptions(initial_data=initial, **form)


def checked_form(data: Any) -> dict:  # (dartil.cli's --config reads with it too)
    """``data`` as a config's JSON form, its parts complete; a ValueError naming what is
    missing or malformed."""
    if not isinstance(data, dict):
        raise ValueError(f"a run config is a JSON object, got {type(data).__name__}")
    missing = [part for part in CONFIG_PARTS if part not in data]
    unknown = sorted(set(data) - set(CONFIG_PARTS))
    if missing or unknown:
        said = [f"missing {', '.join(missing)}"] if missing else []
        said += [f"unknown {', '.join(unknown)}"] if unknown else []
        raise ValueError(f"run config: {'; '.join(said)} (its parts: {', '.join(CONFIG_PARTS)})")
    for part in _NAMED:
        value = data[part]
        if not (
            isinstance(value, dict)
            and isinstance(value.get("name"), str)
            and isinstance(value.get("options", {}), dict)
            and set(value) <= {"name", "options"}
        ):
            raise ValueError(
                f'run config: {part} must be {{"name": "...", "options": {{...}}}}, got {value!r}'
            )
    for part in ("budget", "data", "backend", "persistence"):
        if not isinstance(data[part], dict):
            raise ValueError(f"run config: {part} must be an object, got {data[part]!r}")
    form = {part: data[part] for part in CONFIG_PARTS}
    for part in _NAMED:
        form[part] = {"name": data[part]["name"], "options": dict(data[part].get("options", {}))}
    return form
