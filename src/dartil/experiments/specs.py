"""Declarative specs of the paper's figures: each reads as the figure's protocol.

A :class:`FigureSpec` has panels (:class:`Panel`, one per sub-figure), each a batch size,
a learner, a number of iterations and the methods it compares, and a ``domain``: the
Grid World (Figs. 1, 2, 5) or the driving simulator (Fig. 4). The runner
(:mod:`dartil.experiments.runner`) runs every (panel, method, environment) cell as one
:func:`dartil.train` run: on the Grid World of that ``layout_seed``, or, for driving, one
trial of the algorithm with its own root seed (``environments`` then counts trials).

Iterations. The x-axis of the paper's Figs. 1, 2 and 5 spans about ten batches; the
specs use N = 10 batches after the initial demonstration for M = 20 (up to 201
demonstrations) and N = 15 for M = 10 (up to 151), so both panels of Fig. 1 and the
curves of Figs. 2 and 5 reach the plateau the paper shows.

Scales. ``paper``: 50 random environments (layout seeds 0..49) and 20 evaluation
rollouts per iteration, as in Sec. 6.1. ``quick``: 4 environments and 10 evaluation
rollouts, with the paper's methods and budgets otherwise unchanged (about a minute).

Fig. 4 (driving, :func:`_fig4`): ``paper`` is Sec. 6.2's protocol, 20 trials of M = 100
and N = 4 on 300 x 300 images. ``quick`` is a smaller version that runs in about 15
minutes on 2 CPU cores; its changes are listed in the spec's ``notes``.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from typing import Any

from dartil.experiments.domains import DOMAINS, Scale, domain
from dartil.learners import LEARNERS
from dartil.methods import METHODS, Method, make_method
from dartil.validation import count, optional_count, positive_int

__all__ = [
    "DOMAINS",
    "FIGURES",
    "METRICS",
    "FigureSpec",
    "MethodSpec",
    "Panel",
    "Scale",
    "figure_spec",
]

#: A figure's name, which names its run directory under ``--out``: no path in it.
_RUN_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*")

#: What a figure can plot on its y-axes (columns of the results), and the axis labels.
METRICS = {
    "normalized_reward": "Normalized performance",
    "reward": "Return",
    "success_rate": "Success rate",
    "surrogate_loss_rate": "Surrogate loss (per step, on the learner's rollouts)",
    "supervisor_loss_rate": "Loss on the supervisor's distribution (per step, held out)",
}
#: What a figure's x-axes count: a record's column, by its label.
X_AXES = {
    "demonstrations": "Demonstrations",
    "samples": "Supervisor-labelled steps",
    "interventions": "Interventions (the supervisor's takeovers)",
}
#: A metric's running mean over a run's iterations (the mean of every evaluation since
#: the run began: the authors' driving script reports it): ``running_mean_`` + a metric.
RUNNING_MEAN = "running_mean_"
METRICS.update({RUNNING_MEAN + name: f"{label} (running mean)" for name, label in METRICS.items()})


def _typed(name: str, value: Any, kind: type) -> None:
    """A spec field of the right JSON type (a null title or a "yes" flag fails here, not
    after the cells have run)."""
    if not isinstance(value, kind):
        raise TypeError(f"{name} must be {_KINDS[kind]}, got {value!r}")


_KINDS = {str: "a string", dict: "an object (a dict)", bool: "true or false"}


@dataclass(frozen=True)
class MethodSpec:
    """One line of a panel: a method by its registered name, with its keyword arguments,
    and the paper's label for it.

    Attributes:
        label: the line's name in tables and plots (the paper's).
        method: a key of :data:`dartil.methods.METHODS` (``"bc"``, ``"dagger"``,
            ``"mixture"``, ``"fixed"``, ``"dart"``).
        params: the method's keyword arguments, e.g. ``{"epsilon0": 0.5}``.
        batch_size: M for this line only (Fig. 4's DAgger-50); None: the panel's.
        iterations: N for this line only (the authors' DART from eps_0 = 0.8 ran 8);
            None: the panel's.
    """

    label: str
    method: str
    params: dict[str, Any] = field(default_factory=dict)
    batch_size: int | None = None
    iterations: int | None = None

    def __post_init__(self) -> None:
        _typed("method label", self.label, str)
        _typed(f"method {self.label!r}: params", self.params, dict)
        object.__setattr__(self, "params", dict(self.params))
        try:
            self.build()
            optional_count("batch_size", self.batch_size)
            optional_count("iterations", self.iterations)
        except (TypeError, ValueError) as error:
            raise ValueError(f"method {self.label!r}: {error}") from None

    def build(self) -> Method:
        """The :class:`dartil.methods.Method` this line runs."""
        return make_method(self.method, **self.params)

    def matches(self, method: str, batch_size: int | None = None, **params: Any) -> bool:
        """Whether this line runs ``method`` with (at least) ``params`` at ``batch_size``."""
        given = all(self.params.get(name) == value for name, value in params.items())
        return self.method == method and self.batch_size == batch_size and given


@dataclass(frozen=True)
class Panel:
    """A sub-figure: methods compared at one batch size with one learner."""

    name: str
    batch_size: int
    iterations: int
    learner: str
    methods: tuple[MethodSpec, ...]
    #: Hyperparameters set on the named learner (``set_params``), e.g. the CNN's epochs.
    learner_options: dict = field(default_factory=dict)
    #: Env and supervisor options for this panel, over the spec's (the ablation's variants).
    env_options: dict = field(default_factory=dict)
    supervisor_options: dict = field(default_factory=dict)
    #: Iteration 0 collects a batch of M (a line's own M) rather than one demonstration:
    #: the authors' driving counting (no single-demonstration iteration).
    first_batch: bool = False
    #: Keep every k-th step of each demonstration (``train(subsample=)``): the CoRL
    #: version's MuJoCo protocol keeps 50 of 500; None keeps all.
    subsample: int | None = None
    #: The authors' MuJoCo convention (``train(raw_actions=True)``): the expert's raw
    #: action is the label, the noise is added to it, the env gets the sum clamped.
    raw_actions: bool = False

    def __post_init__(self) -> None:
        _typed("panel name", self.name, str)
        _typed(f"panel {self.name!r}: raw_actions", self.raw_actions, bool)
        for name in ("learner_options", "env_options", "supervisor_options"):
            _typed(f"panel {self.name!r}: {name}", getattr(self, name), dict)
        object.__setattr__(self, "methods", tuple(self.methods))
        if self.learner not in LEARNERS:
            raise ValueError(
                f"panel {self.name!r}: learner must be one of {sorted(LEARNERS)}, "
                f"got {self.learner!r}"
            )
        try:
            for name in ("batch_size", "iterations"):
                positive_int(name, getattr(self, name))
        except ValueError as error:
            raise ValueError(f"panel {self.name!r}: {error}") from None
        if not self.methods:
            raise ValueError(f"panel {self.name!r} has no methods")
        labels = [m.label for m in self.methods]
        if len(set(labels)) != len(labels):
            raise ValueError(f"panel {self.name!r}: method labels must be unique, got {labels}")

    def iterations_of(self, line: MethodSpec) -> int:
        """N for ``line``: its own, else the panel's."""
        return line.iterations or self.iterations

    def line(self, method: str, batch_size: int | None = None, **params: Any) -> MethodSpec:
        """The line running ``method`` with ``params`` (and its own ``batch_size``, if any).

        Of several that match, the one with the fewest other parameters: ``line("dagger")``
        is the indicator-schedule DAgger beside the ``beta`` grid. A KeyError if none does.
        """
        found = [m for m in self.methods if m.matches(method, batch_size, **params)]
        if not found:
            raise KeyError(f"panel {self.name!r} has no line {method} {params or ''}".strip())
        return min(found, key=lambda m: len(m.params))


@dataclass(frozen=True)
class FigureSpec:
    """A figure of the paper: its panels, and the protocol they share."""

    name: str
    title: str
    panels: tuple[Panel, ...]
    environments: int = 50
    eval_rollouts: int = 20
    seed: int = 0
    #: Whether DART's C estimation rollouts count on the x-axis (Fig. 1 leaves them out).
    count_extra_rollouts: bool = False
    notes: str = ""
    extra: dict = field(default_factory=dict)
    domain: str = "gridworld"
    #: Keyword arguments of the domain's env (``gym.make``), e.g. the image size.
    env_options: dict = field(default_factory=dict)
    #: The y-axis: a key of :data:`METRICS` (the summaries and claims use it).
    metric: str = "normalized_reward"
    #: Further metrics, each plotted in a row of its own below the first.
    secondary_metrics: tuple[str, ...] = ()
    #: Axis labels that replace :data:`METRICS`' for this figure.
    labels: dict = field(default_factory=dict)
    #: Options of the domain's supervisor, e.g. the Grid World's value_iteration="authors".
    supervisor_options: dict = field(default_factory=dict)
    #: Which protocol the settings follow: "paper" (the text) or "authors" (their code).
    protocol: str = "paper"
    #: The x-axis (a key of :data:`X_AXES`): demonstrations, or the supervisor-labelled
    #: steps (the gated family's burden); ``extra_x_axes``: further rows of the main
    #: metric against other counts (the interventions).
    x_axis: str = "demonstrations"
    extra_x_axes: tuple[str, ...] = ()
    #: Noise-free supervisor rollouts held out per cell: each record's
    #: ``supervisor_loss_rate`` (the learner's loss on the supervisor's distribution).
    supervisor_rollouts: int = 0

    def __post_init__(self) -> None:
        domain(self.domain)
        if self.x_axis not in ("demonstrations", "samples"):
            raise ValueError(f"x_axis must be 'demonstrations' or 'samples', got {self.x_axis!r}")
        if isinstance(self.extra_x_axes, str):
            raise TypeError(f"extra_x_axes must be a list of counts, got {self.extra_x_axes!r}")
        object.__setattr__(self, "extra_x_axes", tuple(self.extra_x_axes))
        for axis in self.extra_x_axes:
            if axis not in X_AXES:
                raise ValueError(f"extra_x_axes: each one of {sorted(X_AXES)}, got {axis!r}")
        if not isinstance(self.name, str) or not _RUN_NAME.fullmatch(self.name):
            raise ValueError(
                "name must be a plain directory name (letters, digits, '.', '_' and '-', "
                f"not starting with '.'), got {self.name!r}"
            )
        if not self.panels:
            raise ValueError(f"figure {self.name!r} has no panels")
        object.__setattr__(self, "panels", tuple(self.panels))
        _typed("title", self.title, str)
        _typed("notes", self.notes, str)
        _typed("count_extra_rollouts", self.count_extra_rollouts, bool)
        for name in ("extra", "env_options", "labels", "supervisor_options"):
            _typed(name, getattr(self, name), dict)
        if isinstance(self.secondary_metrics, str):
            raise TypeError(
                f"secondary_metrics must be a list of metrics, got {self.secondary_metrics!r}"
            )
        for panel in self.panels:  # each option where it goes: the supervisor's or the env's
            env_options, supervisor_options = self.options_of(panel)
            try:
                DOMAINS[self.domain].check_options(supervisor_options, env_options)
            except ValueError as error:
                raise ValueError(f"panel {panel.name!r}: {error}") from None
        count("environments", self.environments, 1)
        count("supervisor_rollouts", self.supervisor_rollouts, 0)
        count("eval_rollouts", self.eval_rollouts, 1)
        count("seed", self.seed, 0)
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {sorted(PROTOCOLS)}, got {self.protocol!r}")
        object.__setattr__(self, "secondary_metrics", tuple(self.secondary_metrics))
        for metric in (self.metric, *self.secondary_metrics):
            if metric not in METRICS:
                raise ValueError(f"metric must be one of {sorted(METRICS)}, got {metric!r}")
        if "supervisor_loss_rate" in self.metrics and not self.supervisor_rollouts:
            raise ValueError(
                "the metric supervisor_loss_rate needs supervisor_rollouts (the held-out "
                "supervisor rollouts it is measured on)"
            )

    @property
    def metrics(self) -> tuple[str, ...]:
        """Every plotted metric, the main one first."""
        return (self.metric, *self.secondary_metrics)

    @property
    def has_gated_lines(self) -> bool:
        """Whether a line runs a gated method (its table then has the gated counts)."""
        return any(METHODS[m.method].gated for p in self.panels for m in p.methods)

    @property
    def x_label(self) -> str:
        label = X_AXES[self.x_axis]
        return label + (" (with extra rollouts)" if self.count_extra_rollouts else "")

    def label_of(self, metric: str) -> str:
        if metric.startswith(RUNNING_MEAN) and metric not in self.labels:
            return self.label_of(metric.removeprefix(RUNNING_MEAN)) + " (running mean)"
        return self.labels.get(metric, METRICS[metric])

    @property
    def units(self) -> str:
        """What ``environments`` counts: Grid-World layouts, or trials of the algorithm."""
        return DOMAINS[self.domain].units

    @property
    def heading(self) -> str:
        """The title with its count of runs ("3 trials") added, unless the title says it."""
        units = self.units if self.environments != 1 else self.units.removesuffix("s")
        count = f"{self.environments} {units}"
        return self.title if count in self.title else f"{self.title}, {count}"

    def panel(self, **attributes: Any) -> Panel:
        """The one panel whose attributes have these values, e.g. ``panel(batch_size=10)``."""
        found = [p for p in self.panels if all(getattr(p, k) == v for k, v in attributes.items())]
        if len(found) != 1:
            raise KeyError(f"{self.name}: {len(found)} panels have {attributes}, not one")
        return found[0]

    def line(self, method: str, batch_size: int | None = None, **params: Any):
        """(panel, line) of the one panel holding a line of ``method`` with ``params``."""
        found = []
        for panel in self.panels:
            try:
                found.append((panel, panel.line(method, batch_size, **params)))
            except KeyError:
                continue
        if len(found) != 1:
            raise KeyError(f"{self.name}: {len(found)} panels have a line {method} {params}")
        return found[0]

    @property
    def run_name(self) -> str:
        """The run's directory name: the figure's, with the protocol unless the paper's."""
        return self.name if self.protocol == "paper" else f"{self.name}-{self.protocol}"

    def options_of(self, panel: Panel) -> tuple[dict, dict]:
        """(env options, supervisor options) of ``panel``: the spec's, then the panel's."""
        return (
            {**self.env_options, **panel.env_options},
            {**self.supervisor_options, **panel.supervisor_options},
        )

    def at_scale(self, scale: str) -> FigureSpec:
        """The spec with the domain's number of environments (trials) and evaluations."""
        scales = DOMAINS[self.domain].scales
        if scale not in scales:
            raise ValueError(f"scale must be one of {sorted(scales)}, got {scale!r}")
        chosen = scales[scale]
        return dataclasses.replace(
            self, environments=chosen.environments, eval_rollouts=chosen.eval_rollouts
        )

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        for panel in data["panels"]:  # (options added later only where they are set: the
            if not panel["first_batch"]:  # digests of specs without them stay as they were)
                del panel["first_batch"]
            if panel["subsample"] is None:
                del panel["subsample"]
            if not panel["raw_actions"]:
                del panel["raw_actions"]
            for line in panel["methods"]:
                if line["iterations"] is None:
                    del line["iterations"]
        if data["x_axis"] == "demonstrations":
            del data["x_axis"]
        if not data["extra_x_axes"]:
            del data["extra_x_axes"]
        if not data["supervisor_rollouts"]:
            del data["supervisor_rollouts"]
        return data

    @classmethod
    def from_dict(cls, data: dict) -> FigureSpec:
        try:
            panels = tuple(
                Panel(**{**p, "methods": tuple(_method_spec(m) for m in p["methods"])})
                for p in data["panels"]
            )
            return cls(**{**data, "panels": panels})
        except KeyError as error:
            raise ValueError(f"malformed figure spec: it has no field {error}") from None
        except TypeError as error:
            raise ValueError(f"malformed figure spec: {error}") from None


def _method_spec(line: dict) -> MethodSpec:
    if "kind" in line and "method" not in line:
        raise ValueError(
            f"method line {line.get('label')!r} is in the format of dartil 0.1 ('kind', "
            "'epsilon', ...); lines now name a method and its parameters: "
            '{"label": ..., "method": "dart", "params": {"epsilon0": 0.5}}'
        )
    return MethodSpec(**line)


def _dart(eps: float) -> MethodSpec:
    return MethodSpec(f"DART eps0={eps:g}", "dart", {"epsilon0": eps})


def _fig1(scale: str, dagger_beta_grid: bool = False) -> FigureSpec:
    methods = [
        MethodSpec("Supervised", "bc"),
        MethodSpec("DAgger", "dagger"),
        MethodSpec("50/50", "mixture", {"beta": 0.5}),
        _dart(0.4),
        _dart(0.5),
    ]
    if dagger_beta_grid:
        methods += [
            MethodSpec(f"DAgger beta={b / 10:g}", "dagger", {"beta": b / 10}) for b in range(1, 10)
        ]
    return FigureSpec(
        name="fig1",
        title="Fig. 1: small and large batch sizes (LinearSVC)",
        panels=tuple(
            Panel(
                f"M = {m}", batch_size=m, iterations=n, learner="linear-svc", methods=tuple(methods)
            )
            for m, n in ((10, 15), (20, 10))
        ),
        notes="DART's 5 estimation rollouts per iteration are off the x-axis, as in the paper.",
        extra={"dagger_beta_grid": dagger_beta_grid},
    ).at_scale(scale)


def _fig2(scale: str, full_grid: bool | None = None) -> FigureSpec:
    if full_grid is None:  # the quick scale runs eps in {0.2, 0.5, 0.8} only
        full_grid = scale != "quick"
    grid = [e / 10 for e in range(1, 10)] if full_grid else [0.2, 0.5, 0.8]
    return FigureSpec(
        name="fig2",
        title="Fig. 2: fixed against adaptive noise (M = 10, LinearSVC)",
        panels=(
            Panel(
                "A: fixed eps",
                10,
                15,
                "linear-svc",
                tuple(MethodSpec(f"eps={e:g}", "fixed", {"epsilon": e}) for e in grid),
            ),
            Panel(
                "B: DART from eps0",
                10,
                15,
                "linear-svc",
                tuple(MethodSpec(f"eps0={e:g}", "dart", {"epsilon0": e}) for e in grid),
            ),
        ),
    ).at_scale(scale)


def _fig5(scale: str) -> FigureSpec:
    grid = [e / 10 for e in range(11)]
    methods = tuple(MethodSpec(f"eps={e:g}", "fixed", {"epsilon": e}) for e in grid)
    return FigureSpec(
        name="fig5",
        title="Fig. 5: sweeping a fixed eps for two learners (M = 10)",
        panels=(
            Panel("A: LinearSVC", 10, 15, "linear-svc", methods),
            Panel("B: decision tree, depth 4", 10, 15, "tree", methods),
        ),
    ).at_scale(scale)


#: Fig. 4 at each scale: (image side in pixels, M, CNN epochs).
_FIG4 = {"paper": (300, 100, 10), "quick": (64, 20, 5)}


def _fig4(scale: str) -> FigureSpec:
    """Sec. 6.2: DART against DAgger with large batches on the driving simulator."""
    if scale not in _FIG4:
        raise ValueError(f"scale must be one of {sorted(_FIG4)}, got {scale!r}")
    size, m, epochs = _FIG4[scale]
    half = m // 2
    methods = (
        MethodSpec("Supervised", "bc"),
        MethodSpec("DAgger", "dagger"),
        MethodSpec(f"DAgger-{half}", "dagger", batch_size=half),
        MethodSpec("50/50", "mixture", {"beta": 0.5}),
        MethodSpec("DART", "dart", {"epsilon0": 0.5, "estimation_rollouts": 10}),
    )
    notes = (
        "DART's 10 estimation rollouts per iteration count on the x-axis, as in the paper. "
        f"Every fit trains the CNN from scratch for {epochs} epochs in fp32, as the paper's "
        "protocol does (the learner is refit on the aggregate each iteration); "
        "CNNClassifier's warm_start, early_stopping and precision='bf16' would change it."
    )
    if scale == "quick":
        notes += (
            f" Quick scale: {size} x {size} images of the same 30 m view (not 300 x 300), "
            f"M = {m} (not 100) and DAgger-{half} (not DAgger-50), {epochs} CNN epochs per "
            "fit (not 10), fewer trials; N = 4, C = 10, eps0 = 0.5 as in the paper."
        )
    return FigureSpec(
        name="fig4",
        title="Fig. 4: driving simulator (CNN on images)",
        panels=(
            Panel(
                f"M = {m}",
                batch_size=m,
                iterations=4,
                learner="cnn",
                methods=methods,
                learner_options={"epochs": epochs},
            ),
        ),
        count_extra_rollouts=True,
        notes=notes,
        domain="driving",
        env_options={"image_size": size, "pixels_per_meter": size / 30.0},
        metric="reward",
        labels={"reward": "Time steps before a crash"},
    ).at_scale(scale)


def _lunar(scale: str) -> FigureSpec:
    """Continuous actions: Gymnasium's LunarLander, its heuristic as the supervisor."""
    methods = (
        MethodSpec("Supervised", "bc"),
        MethodSpec("DAgger", "dagger"),
        MethodSpec("Fixed Sigma=0.1 I", "fixed", {"covariance": 0.1}),
        MethodSpec("DART (Gaussian)", "dart", {"covariance0": 0.0, "estimation_rollouts": 2}),
    )
    return FigureSpec(
        name="lunar",
        title="LunarLander, continuous actions (torch MLP)",
        panels=(
            Panel(
                "M = 2",
                batch_size=2,
                iterations=6,
                learner="torch-mlp",
                methods=methods,
                learner_options={"epochs": 20},
            ),
        ),
        count_extra_rollouts=True,
        notes=(
            "DART's 2 noisy-supervisor rollouts per estimate count on the x-axis. DART "
            "starts noise-free (Sigma_0 = 0) and sets Sigma from the learner's errors."
        ),
        domain="lunar",
        metric="reward",
        secondary_metrics=("success_rate",),
    ).at_scale(scale)


#: The CoRL version's MuJoCo learner (BerkeleyAutomation/DART 0e527fa, net/knet.py and
#: test_*.py:27-29): 64-64 tanh, linear output, MSE, Adam lr 0.01, batches of 128, 50
#: epochs, 5% held out, whitened inputs (raw targets), re-initialised at every fit.
_MUJOCO_MLP = {
    "hidden_layer_sizes": [64, 64],
    "activation": "tanh",
    "learning_rate": 0.01,
    "batch_size": 128,
    "epochs": 50,
    "holdout_fraction": 0.05,
    "standardize_targets": False,
}
#: (trials, N) per scale: the paper's 10 trials of 20 iterations; quick, 2 of 10.
_MUJOCO = {"paper": 19, "quick": 9}


def _mujoco(scale: str, tasks: tuple[str, ...] | None = None) -> FigureSpec:
    """The CoRL version's MuJoCo experiments (test.sh at 0e527fa): one supervisor rollout
    an iteration, subsampled to 50 steps; DART's Sigma from the held-out steps of the last
    5 demonstrations, updated before iterations 1 and 7."""
    from dartil.envs.mujoco import MUJOCO_TASKS

    if scale not in _MUJOCO:
        raise ValueError(f"scale must be one of {sorted(_MUJOCO)}, got {scale!r}")
    updates = [1, 7]
    dagger = {"beta": 0.5, "beta_schedule": "squared"}
    methods = (
        MethodSpec("BC", "bc"),
        MethodSpec("DAgger", "dagger", dagger),
        MethodSpec("DAgger-B", "dagger", {**dagger, "actor_updates": updates}),
        MethodSpec(
            "DART",
            "dart",
            {
                "covariance0": 0.0,
                "estimate_on": "held-out",
                "estimation_window": 5,
                "updates": updates,
            },
        ),
        MethodSpec("Isotropic", "fixed", {"covariance": 1.0}),
    )
    panels = tuple(
        Panel(
            task.removesuffix("-v5"),
            batch_size=1,
            iterations=_MUJOCO[scale],
            learner="torch-mlp",
            methods=methods,
            learner_options=dict(_MUJOCO_MLP),
            env_options={"task": task},
            subsample=10,
        )
        for task in (tasks or MUJOCO_TASKS)
    )
    return FigureSpec(
        name="mujoco",
        title="The published version's MuJoCo experiments (64-64 tanh MLP, T = 500)",
        panels=panels,
        notes=(
            "One supervisor rollout an iteration, every 10th step kept (from a random "
            "offset), the others held out; DART's Sigma is the mean of the learner's error "
            "second moment over the held-out steps of the last 5 demonstrations, set before "
            "iterations 1 and 7 (Sigma_0 = 0); DAgger's beta is 0.5 then squared each "
            "iteration, DAgger-B's acting learner refit only before iterations 1 and 7; "
            "Isotropic is Sigma = I. Normalised reward: the learner's return over the "
            "noise-free expert's."
        ),
        domain="mujoco",
        metric="normalized_reward",
        secondary_metrics=("reward",),
    ).at_scale(scale)


#: The appendix's random covariances: tr Sigma (test.sh at 0e527fa; Humanoid's are 0.005,
#: 0.05 and 10).
RANDOM_TRACES = (0.005, 0.5, 5.0)


def _mujoco_random(scale: str, tasks: tuple[str, ...] | None = None) -> FigureSpec:
    """The CoRL version's appendix: fixed noise of a random Sigma = W^T W scaled to a
    trace, W drawn anew each trial (``experiments/test_rand.py:56-59`` at 0e527fa), beside
    DART on the same protocol (its cells are the MuJoCo figure's, seed for seed)."""
    spec = _mujoco(scale, tasks)
    dart = next(m for p in spec.panels for m in p.methods if m.method == "dart")
    randoms = tuple(
        MethodSpec(f"Random tr={trace:g}", "fixed", {"random_trace": trace})
        for trace in RANDOM_TRACES
    )
    panels = tuple(dataclasses.replace(p, methods=(dart, *randoms)) for p in spec.panels)
    return dataclasses.replace(
        spec,
        name="mujoco-random",
        title="The published version's appendix: DART against random covariances (T = 500)",
        panels=panels,
        notes=(
            "The MuJoCo figure's protocol (one supervisor rollout an iteration, every 10th "
            "step kept); beside DART, the supervisor with fixed noise N(0, Sigma), Sigma = "
            "W^T W scaled to trace 0.005, 0.5 or 5, W's entries N(0, 1) drawn from each "
            "trial's seed. Normalised reward: the learner's return over the noise-free "
            "expert's."
        ),
    )


def _mujoco_caps(scale: str, tasks: tuple[str, ...] = ("Hopper-v5",)) -> FigureSpec:
    """What caps the learners near half the expert (issue 43): BC and DART under the
    authors' convention, the protocol beside one change at a time: every step kept
    (DART's Sigma then from one extra rollout of its noisy supervisor per update, as no
    step is held out), 300 epochs rather than 50, the targets standardised."""
    base = _mujoco_authors(_mujoco(scale, tasks))
    panels = []
    for panel in base.panels:
        lines = tuple(m for m in panel.methods if m.label in ("BC", "DART"))
        protocol = dataclasses.replace(panel, name=f"{panel.name}: the protocol", methods=lines)
        every = dataclasses.replace(
            _with_params(protocol, "dart", estimate_on="extra", estimation_rollouts=1),
            name=f"{panel.name}: every step kept",
            subsample=None,
        )
        every = dataclasses.replace(
            every,
            methods=tuple(
                dataclasses.replace(
                    m, params={k: v for k, v in m.params.items() if k != "estimation_window"}
                )
                for m in every.methods
            ),
        )
        options = protocol.learner_options
        panels += [
            protocol,
            every,
            dataclasses.replace(
                protocol,
                name=f"{panel.name}: 300 epochs",
                learner_options={**options, "epochs": 300},
            ),
            dataclasses.replace(
                protocol,
                name=f"{panel.name}: targets standardised",
                learner_options={**options, "standardize_targets": True},
            ),
        ]
    return dataclasses.replace(
        base,
        name="mujoco-caps",
        title="What caps the MuJoCo learners: one change at a time [the authors' convention]",
        panels=tuple(panels),
        notes=(
            base.notes + " Beside the protocol, one change at a time: every step of each "
            "demonstration kept (DART's Sigma from one extra rollout of its noisy supervisor "
            "per update, no step being held out), 300 epochs rather than 50, the regression "
            "targets standardised."
        ),
    )


def _mujoco_caps_walker2d(scale: str) -> FigureSpec:
    """:func:`_mujoco_caps` on Walker2d, a figure of its own so that Hopper's finished
    cells keep their spec (a cell's digest is its whole figure's)."""
    return dataclasses.replace(
        _mujoco_caps(scale, ("Walker2d-v5",)),
        name="mujoco-caps-walker2d",
        title="What caps the MuJoCo learners on Walker2d: one change at a time [the authors' "
        "convention]",
    )


# -- the gated interactive family beside DART (issue 47) -----------------------------------
def _gated_lines(tau: float, noise: dict, safety: str | None = None) -> tuple[MethodSpec, ...]:
    """HG-DAgger's simulated human, SafeDAgger, EnsembleDAgger and LazyDAgger (its
    ``noise`` during interventions), each at discrepancy ``tau``."""
    human = {"tau": tau, **({"safety": safety} if safety else {})}
    return (
        MethodSpec("HG-DAgger", "hg-dagger", human),
        MethodSpec("SafeDAgger", "safe-dagger", {"tau": tau}),
        MethodSpec("EnsembleDAgger", "ensemble-dagger", {"discrepancy_threshold": tau}),
        MethodSpec("LazyDAgger", "lazy-dagger", {"tau": tau, **noise}),
    )


def _interactive_spec(spec: FigureSpec, name: str, title: str, note: str) -> FigureSpec:
    """A figure of the gated family: x the supervisor-labelled steps, a row against the
    interventions."""
    return dataclasses.replace(
        spec,
        name=name,
        title=title,
        notes=note,
        x_axis="samples",
        extra_x_axes=("interventions",),
        count_extra_rollouts=False,
        environments=min(spec.environments, 10),  # (the 10 trials at paper scale)
    )


_GATED_NOTE = (
    " The gated methods' learner drives from iteration 1 and the supervisor takes over "
    "where the gate says so; only its steps are labelled. HG-DAgger's human is simulated "
    "(takes over past the discrepancy tau, hands back after 5 agreeing steps); SafeDAgger "
    "and LazyDAgger learn a classifier of where the learner errs past tau (LazyDAgger "
    "hands back below tau / 2 and injects noise while the supervisor acts); "
    "EnsembleDAgger gates by 5 bootstrap members' variance and the discrepancy."
)


def _interactive_gridworld(scale: str) -> FigureSpec:
    """The Grid World (Fig. 1's M = 10, N = 15) with LinearSVC and a tree."""
    lines = (
        MethodSpec("Supervised", "bc"),
        MethodSpec("DAgger", "dagger"),
        _dart(0.5),
        *_gated_lines(0.5, {"epsilon": 0.2}),
    )
    panels = tuple(
        Panel(label, batch_size=10, iterations=15, learner=learner, methods=lines)
        for label, learner in (("LinearSVC", "linear-svc"), ("Decision tree", "tree"))
    )
    base = FigureSpec(name="interactive-gridworld", title="", panels=panels).at_scale(scale)
    return _interactive_spec(
        base,
        "interactive-gridworld",
        "The gated interactive family beside DART: the Grid World (M = 10)",
        "Discrete actions: any disagreement counts past tau; LazyDAgger's noise is eps = 0.2."
        + _GATED_NOTE,
    )


def _interactive_lunar(scale: str) -> FigureSpec:
    """LunarLander's continuous figure (M = 2, N = 6, torch MLP) with the gated family."""
    spec = _lunar(scale)
    (panel,) = spec.panels
    kept = tuple(m for m in panel.methods if m.method != "fixed")
    lines = (*kept, *_gated_lines(0.5, {"covariance": 0.1}))
    return _interactive_spec(
        dataclasses.replace(spec, panels=(dataclasses.replace(panel, methods=lines),)),
        "interactive-lunar",
        "The gated interactive family beside DART: LunarLander, continuous actions",
        "tau = 0.5 on actions in [-1, 1]^2; LazyDAgger's noise is Sigma = 0.1 I." + _GATED_NOTE,
    )


def _interactive_hopper(scale: str) -> FigureSpec:
    """Hopper under the authors' action convention, one rollout an iteration, with the
    gated family, every labelled step kept (a person's labels are the cost the gated
    family cuts: none is thrown away; ``mujoco-caps``' "every step kept" panel, DART's
    Sigma from one extra rollout of its noisy supervisor per update). HG-DAgger's human
    also takes over where the hopper is about to fall."""
    base = _mujoco_authors(_mujoco(scale, ("Hopper-v5",)))
    (panel,) = base.panels
    every = _with_params(panel, "dart", estimate_on="extra", estimation_rollouts=1)
    kept = tuple(
        dataclasses.replace(
            m, params={k: v for k, v in m.params.items() if k != "estimation_window"}
        )
        for m in every.methods
        if m.label in ("BC", "DAgger", "DART")
    )
    lines = (*kept, *_gated_lines(1.0, {"covariance": 0.04}, safety="fall"))
    spec = _with_supervisor_loss(
        dataclasses.replace(
            base, panels=(dataclasses.replace(panel, methods=lines, subsample=None),)
        )
    )
    return _interactive_spec(
        spec,
        "interactive-hopper",
        "The gated interactive family beside DART: Hopper [the authors' convention]",
        "One rollout an iteration, every labelled step kept (DART's Sigma from one extra "
        "rollout of its noisy supervisor, before iterations 1 and 7); the authors' action "
        "convention. tau = 1 on Hopper's raw actions; LazyDAgger's noise is Sigma = 0.04 I; "
        "HG-DAgger's human also takes over where the torso angle passes 3/4 of its healthy "
        "range." + _GATED_NOTE,
    )


def _thrifty(
    spec: FigureSpec,
    name: str,
    params: dict,
    success: str = "as the env defines it, or the line's success_return",
) -> FigureSpec:
    """ThriftyDAgger alone on ``spec``'s panels and trials: a figure of its own, so that
    the committed cells of the gated figure keep their spec. Each cell depends only on
    its panel, line and trial, so its numbers are the ones it would have inside that
    figure, and the two are read side by side. ``success`` says, in the notes, what the
    line counts as the task's success."""
    line = MethodSpec("ThriftyDAgger", "thrifty-dagger", params)
    panels = tuple(dataclasses.replace(panel, methods=(line,)) for panel in spec.panels)
    return dataclasses.replace(
        spec,
        name=name,
        title=spec.title.replace("The gated interactive family", "ThriftyDAgger"),
        panels=panels,
        notes=spec.notes + " ThriftyDAgger (Hoque et al. 2021): EnsembleDAgger's novelty "
        "beside a learned risk 1 - Q of failing the task, thresholds at a target rate of "
        f"0.1; success {success}.",
    )


def _interactive_gridworld_thrifty(scale: str) -> FigureSpec:
    """ThriftyDAgger on the gated Grid World figure's panels (success: a return of at
    least 0, the goal reached in time)."""
    return _thrifty(
        _interactive_gridworld(scale),
        "interactive-gridworld-thrifty",
        {"tau": 0.5, "success_return": 0.0},
    )


def _interactive_lunar_thrifty(scale: str) -> FigureSpec:
    """ThriftyDAgger on the gated LunarLander figure's panel (success: the env's 200)."""
    return _thrifty(_interactive_lunar(scale), "interactive-lunar-thrifty", {"tau": 0.5})


def _interactive_hopper_thrifty(scale: str) -> FigureSpec:
    """ThriftyDAgger on the gated Hopper figure's panel: the same tau = 1 as its other
    gates, and success as not falling (``success="survival"``: Hopper defines no success;
    its failure is the fall that terminates the episode)."""
    return _thrifty(
        _interactive_hopper(scale),
        "interactive-hopper-thrifty",
        {"tau": 1.0, "success": "survival"},
        "as not falling (Hopper terminates the episode at a fall): Q is the discounted "
        "chance of not falling, 1 - gamma^(steps to the fall)",
    )


#: Figures run together under one name (``dartil reproduce interactive``).
FIGURE_GROUPS = {
    "interactive": (
        "interactive-gridworld",
        "interactive-lunar",
        "interactive-hopper",
        "interactive-gridworld-thrifty",
        "interactive-lunar-thrifty",
        "interactive-hopper-thrifty",
    ),
}


# -- the authors' protocol: each difference from the text, one function of a panel ----------
def _with_env(panel: Panel, **options) -> Panel:
    return dataclasses.replace(panel, env_options={**panel.env_options, **options})


def _with_params(panel: Panel, method: str, **params) -> Panel:
    lines = tuple(
        dataclasses.replace(m, params={**m.params, **params}) if m.method == method else m
        for m in panel.methods
    )
    return dataclasses.replace(panel, methods=lines)


def _with_iterations(panel: Panel, figure: str) -> Panel:
    """N as the authors' scripts set it (their ITER fits, so N = ITER - 1): ITER = 8 at
    M = 10 and 4 at M = 20 (every ``*_10ld.py`` / ``*_20ld.py`` of Feb 16-24); Fig. 5's
    sweep ran ITER = 15 at M = 1 (``beta_baselines/``, bdd709c). A line with its own M
    gets its own N (docs/gridworld-authors.md)."""
    if figure == "fig5":
        return dataclasses.replace(panel, batch_size=1, iterations=14)
    per_batch = {10: 7, 20: 3}
    lines = tuple(
        dataclasses.replace(m, iterations=per_batch.get(m.batch_size, 7)) if m.batch_size else m
        for m in panel.methods
    )
    return dataclasses.replace(panel, iterations=per_batch.get(panel.batch_size, 7), methods=lines)


#: C, the J rollouts of the authors' DART: ``INIT_SAMPLES`` of the script's
#: ``uniform_param.py``: 20 in the Feb 16 scripts whose runs Fig. 2B plots (feb16/, at
#: 44fe41a), 50 in the Feb 23-24 ones behind Fig. 1's DART (feb23/4, feb23/5, df25091).
_AUTHORS_C = {"fig1": 50}
#: The figures whose DART ran with the freeze (scikit_supervise.py:125-126 at 44fe41a,
#: live on Feb 16 from 9981217 to 4492d24: the feb16/ runs); Fig. 1's did not (df25091).
_FROZEN = ("fig2", "ablation")


#: What the authors' grid-world code (jon--lee/grid) does differently from the paper's
#: text, one difference at a time (``dartil reproduce ablation`` switches each on). Each is
#: a function of a panel and the figure's name: some rules differ between the scripts
#: behind each figure (docs/gridworld-authors.md audits them).
AUTHORS_DIFFERENCES = {
    "15 x 15 grid": lambda p, f: _with_env(p, size=15),
    "start (0, 0), uniform goal": lambda p, f: _with_env(p, layout="authors"),
    "their slip model": lambda p, f: _with_env(p, slip="authors"),
    "their value iteration": lambda p, f: dataclasses.replace(
        p, supervisor_options={**p.supervisor_options, "value_iteration": "authors"}
    ),
    "eps-greedy uniform over K": lambda p, f: _with_params(
        _with_params(p, "fixed", law="uniform"), "dart", law="uniform"
    ),
    "grid search at the mean J": lambda p, f: _with_params(
        p,
        "dart",
        update="grid",
        grid=10,
        grid_statistic="mean-loss",
        estimation_rollouts=_AUTHORS_C.get(f, 20),
    ),
    "the freeze below eps 0.15": lambda p, f: (
        _with_params(p, "dart", freeze_below=0.15) if f in _FROZEN else p
    ),
    "their iterations": _with_iterations,
}


def _authors(spec: FigureSpec) -> FigureSpec:
    """The spec as the authors' code ran it: every difference of AUTHORS_DIFFERENCES."""
    if spec.domain != "gridworld" or spec.name == "ablation":
        raise ValueError(
            f"protocol='authors' applies to fig1, fig2, fig4, fig5, mujoco and "
            f"mujoco-random, not {spec.name} (the ablations run both protocols themselves)"
        )
    panels = tuple(_all_differences(panel, spec.name) for panel in spec.panels)
    note = (
        "The authors' protocol (their code): "
        + "; ".join(AUTHORS_DIFFERENCES)
        + ". The figure's methods and learners are the paper's; docs/gridworld-authors.md "
        "gives each rule's source."
    )
    return _as_authors(spec, panels, note)


def _as_authors(spec, panels, note: str, tag: str = "the authors' protocol", **changes):
    """``spec`` under the authors' protocol: its ``panels``, its title tagged, ``note``
    after its notes."""
    return dataclasses.replace(
        spec,
        title=f"{spec.title} [{tag}]",
        panels=tuple(panels),
        notes=(spec.notes + " " + note).strip(),
        protocol="authors",
        **changes,
    )


def _all_differences(panel: Panel, figure: str, differences=None) -> Panel:
    """``panel`` with every one of ``differences`` (the Grid World's by default)."""
    for change in (AUTHORS_DIFFERENCES if differences is None else differences).values():
        panel = change(panel, figure)
    return panel


def _one_at_a_time(text: Panel, figure: str, differences: dict) -> tuple[Panel, ...]:
    """An ablation's panels: ``text``, then each difference alone, then all of them."""
    alone = [
        dataclasses.replace(change(text, figure), name=f"+ {name}")
        for name, change in differences.items()
    ]
    every = _all_differences(text, figure, differences)
    return (text, *alone, dataclasses.replace(every, name="all: the authors' protocol"))


#: What the authors' driving experiment (WesleyHsieh/gym-driving, branch ray_int, 8bed2f1;
#: the CNN in mdlaskey/DeepLfD, ray_int, 8db7b4b) does differently from Sec. 6.2, one
#: difference at a time (``dartil reproduce fig4-ablation``). docs/driving-authors.md
#: gives the file:line of each. As committed their DART script runs without noise
#: (``params=[0.0]``, ray_exp_algorithm_dart.py:99-100, 111, 183): these rules take its
#: evident completion, eps from 0.5 and updated after each evaluation.
FIG4_AUTHORS_DIFFERENCES = {
    # dagger_agent.py:19-27: the first batch is M supervisor rollouts, then N = 3 more.
    "the first batch is M demonstrations": lambda p, f: dataclasses.replace(
        _with_params(p, "dart", first_update=0), first_batch=True, iterations=3
    ),
    # dart_agent.py:23-27, 46-70: randint(5) over all actions; cal_eps pools every
    # evaluation so far (J re-weighted to T = 100) and grid-searches linspace(0, 1, 100)
    # of (e/5)^J (1-e)^(100-J) at the mean J (the same argmax as e/4: grid_epsilon); no
    # extra rollouts.
    "their noise rule": lambda p, f: _with_params(
        _with_params(p, "fixed", law="uniform"),
        "dart",
        law="uniform",
        update="grid",
        grid=100,
        grid_statistic="mean-loss",
        estimate_on="evaluation",
        pooled=True,
    ),
    # deep_learner.py:30-38 and tensornet.py:101-128: fine-tuned, at most 2000 steps of
    # 200 drawn over trajectories, stopped at held-out accuracy 0.90 or training 0.95.
    "fine-tuned, accuracy stop": lambda p, f: dataclasses.replace(
        p,
        learner_options={
            **p.learner_options,
            "warm_start": True,
            "max_steps": 2000,
            "batch_size": 200,
            "stop_accuracy": (0.90, 0.95),
            "held_out_batch": 50,
            "validation_fraction": 0.1,
        },
    ),
    # tensornet.py:212-225, net_driving.py:50, 70: SAME 7 x 7 x 5, 120 hidden units,
    # N(0, 0.005) weights, momentum SGD 0.003 / 0.9; a 300 x 300 crop of the 512 screen,
    # where a car (50 px) is a sixth of the view: 24 m of dartil's road.
    "their network and view": lambda p, f: _with_env(
        dataclasses.replace(
            p,
            learner_options={
                **p.learner_options,
                "padding": "same",
                "hidden_units": 120,
                "init_std": 0.005,
                "learning_rate": 0.003,
                "momentum": 0.9,
            },
        ),
        pixels_per_meter=p.env_options.get("image_size", 300) / 24.0,
    ),
}


def _fig4_authors(spec: FigureSpec) -> FigureSpec:
    """Fig. 4 as the authors' driving code ran it, reported per iteration and, beside
    it, as their running mean (supervised_agent.py:65-66, 83)."""
    panels = [  # (the view needs the image size: the spec's env options go to the panel)
        _all_differences(_with_env(p, **spec.env_options), spec.name, FIG4_AUTHORS_DIFFERENCES)
        for p in spec.panels
    ]
    note = (
        "The authors' protocol (their driving code): "
        + "; ".join(FIG4_AUTHORS_DIFFERENCES)
        + "; the running mean reported beside the per-iteration values. Their DART script "
        "as committed injects no noise: its adaptive form is inferred (docs/"
        "driving-authors.md)."
    )
    return _as_authors(
        spec,
        panels,
        note,
        secondary_metrics=(RUNNING_MEAN + spec.metric, *spec.secondary_metrics),
        labels={**spec.labels, RUNNING_MEAN + spec.metric: "Running mean of the time steps"},
    )


def _mujoco_authors(spec: FigureSpec) -> FigureSpec:
    """The MuJoCo figures under the authors' action convention (BerkeleyAutomation/DART
    0e527fa: the label is the TRPO policy's raw mean, ``supervisor.py:11-14``; the noise
    is added to it, ``statistics.py:120-122``; MuJoCo's ``ctrllimited`` clamps the sum),
    with the learner's surrogate loss plotted, as the paper's Fig. 4 and the appendix's
    random-Sigma figure plot it (``plot_loss_rand.py:37-76``)."""
    if spec.protocol == "authors":  # (mujoco-caps is built under it)
        return spec
    panels = tuple(dataclasses.replace(p, raw_actions=True) for p in spec.panels)
    note = (
        "The authors' action convention: the expert's raw (unclipped) mean is the label, "
        "the noise is added to it and the env gets the sum clamped to the bounds; the "
        "learner regresses the raw labels and its action is clamped when it acts."
    )
    metrics = tuple(dict.fromkeys(("surrogate_loss_rate", *spec.secondary_metrics)))
    return _as_authors(spec, panels, note, "the authors' convention", secondary_metrics=metrics)


#: Noise-free supervisor rollouts held out per run where a figure shows the learner's
#: loss on the supervisor's distribution (``supervisor_loss_rate``).
SUPERVISOR_ROLLOUTS = 5


def _with_supervisor_loss(spec: FigureSpec) -> FigureSpec:
    """``spec`` with the learner's loss on the supervisor's distribution beside its loss
    on its own: :data:`SUPERVISOR_ROLLOUTS` held-out noise-free rollouts per run."""
    return dataclasses.replace(
        spec,
        supervisor_rollouts=SUPERVISOR_ROLLOUTS,
        secondary_metrics=(*spec.secondary_metrics, "supervisor_loss_rate"),
    )


def _authors_any(spec: FigureSpec) -> FigureSpec:
    """The authors' protocol of a Grid-World figure, of Fig. 4 or of the MuJoCo ones (the
    MuJoCo figure and its appendix with the loss on the supervisor's distribution beside
    the loss the paper plots, issue 43)."""
    if spec.name == "fig4":
        return _fig4_authors(spec)
    if spec.domain == "mujoco":
        if spec.protocol == "authors":  # (mujoco-caps, interactive-hopper: built under it)
            return spec
        return _with_supervisor_loss(_mujoco_authors(spec))
    return _authors(spec)


def _fig4_ablation(scale: str) -> FigureSpec:
    """Fig. 4's text, then each of the authors' driving differences alone, then all, on
    the two lines the claim compares (DAgger and DART: a cell is minutes at quick scale)."""
    text_spec = _fig4(scale)
    (text,) = text_spec.panels
    compared = tuple(m for m in text.methods if m.label in ("DAgger", "DART"))
    text = _with_env(
        dataclasses.replace(text, name="the paper's text", methods=compared),
        **text_spec.env_options,
    )
    return dataclasses.replace(
        text_spec,
        name="fig4-ablation",
        title="Fig. 4: from the paper's text to the authors' driving code, one change at a time",
        panels=_one_at_a_time(text, "fig4", FIG4_AUTHORS_DIFFERENCES),
        env_options={},
        secondary_metrics=(RUNNING_MEAN + "reward",),
    )


#: The protocols a figure can follow: the paper's text, or the authors' code (the
#: Grid-World figures and Fig. 4).
PROTOCOLS = {"paper": lambda spec: spec, "authors": _authors_any}


def _ablation(scale: str) -> FigureSpec:
    """Each of the authors' differences alone, then all, on the headline cells."""
    lines = (
        MethodSpec("Fixed eps=0.8", "fixed", {"epsilon": 0.8}),
        MethodSpec("DART eps0=0.8", "dart", {"epsilon0": 0.8}),
        MethodSpec("Fixed eps=0.5", "fixed", {"epsilon": 0.5}),
        MethodSpec("DAgger M=10", "dagger"),
        MethodSpec("DAgger M=20", "dagger", batch_size=20),
    )
    text = Panel("the paper's text", 10, 15, "linear-svc", lines)
    return FigureSpec(
        name="ablation",
        title="From the paper's text to the authors' code, one difference at a time",
        panels=_one_at_a_time(text, "ablation", AUTHORS_DIFFERENCES),
        notes=(
            "Fig. 2's headline cells (fixed eps 0.8 and 0.5, DART from 0.8; M = 10) and "
            "Fig. 1's DAgger at M = 10 and M = 20, LinearSVC; the last iteration of each."
        ),
    ).at_scale(scale)


#: The figures ``dartil reproduce`` knows, by name.
FIGURES = {
    "fig1": _fig1,
    "fig2": _fig2,
    "fig4": _fig4,
    "fig5": _fig5,
    "lunar": _lunar,
    "ablation": _ablation,
    "fig4-ablation": _fig4_ablation,
    "mujoco": _mujoco,
    "mujoco-random": _mujoco_random,
    "mujoco-caps": _mujoco_caps,
    "mujoco-caps-walker2d": _mujoco_caps_walker2d,
    "interactive-gridworld": _interactive_gridworld,
    "interactive-lunar": _interactive_lunar,
    "interactive-hopper": _interactive_hopper,
    "interactive-gridworld-thrifty": _interactive_gridworld_thrifty,
    "interactive-lunar-thrifty": _interactive_lunar_thrifty,
    "interactive-hopper-thrifty": _interactive_hopper_thrifty,
}


def figure_spec(name: str, scale: str = "paper", protocol: str = "paper", **options) -> FigureSpec:
    """The spec of figure ``name`` at ``scale`` (``quick`` or ``paper``), following
    ``protocol`` (``"paper"``, the text; ``"authors"``, their code: Grid-World figures)."""
    if name not in FIGURES:
        raise ValueError(f"figure must be one of {sorted(FIGURES)}, got {name!r}")
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {sorted(PROTOCOLS)}, got {protocol!r}")
    return PROTOCOLS[protocol](FIGURES[name](scale, **options))
