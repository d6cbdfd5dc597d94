"""The paper's Grid World (Sec. 6.1 and the appendix).

A ``size x size`` grid (30 x 30 in the paper). The agent observes its ``(x, y)`` cell and
chooses one of five actions, ``Left`` (x - 1), ``Right`` (x + 1), ``Forward`` (y + 1),
``Backward`` (y - 1) and ``Stay``.

Dynamics. Moves are clipped by the walls: a move into a wall leaves the agent where it is.
The "adjacent states" of a cell are the distinct cells its five actions lead to: itself
and its in-grid neighbours (five in the interior, four on an edge, three in a corner).
With probability ``1 - slip_probability`` (0.84) the agent lands on the intended cell
(the intended action's outcome); with probability ``slip_probability`` (0.16) it lands on
one of the *other* adjacent states, uniformly at random: 0.04 each in the interior, 0.16/3
on an edge, 0.08 in a corner. So the agent always lands on the intended cell with
probability exactly 0.84, borders included.

Rewards. Entering (or staying on) the goal pays +10, a penalty state -10, any other cell
-0.02, for every step, so the goal keeps paying while the agent stays on it. Nothing is
terminal: every episode lasts exactly ``horizon`` (T = 70) steps and ends truncated.

Layout. Drawn from ``layout_seed`` alone: the start cell uniformly at random; the goal
uniformly among the cells at Manhattan distance between ``size // 2`` and ``horizon // 2``
from the start (15 to 35 in the paper's setting: far enough to be a task, near enough that
the supervisor reaches it well within T with the slips); then every other cell is a
penalty state with probability ``penalty_probability`` (0.08), never the start or goal.

The authors' variants (their code, ``jon--lee/grid``; ``dartil reproduce ... --protocol
authors``). ``layout="authors"``: the start is always (0, 0) and the goal a uniformly
random other cell; penalties as above. ``slip="authors"``: the executed action's outcome is
the intended one w.p. ``1 - slip_probability`` (0.8), each of the other four actions'
outcomes w.p. ``slip_probability / 5`` (0.04; into a wall: stay), and the remaining
``slip_probability / 5`` stays put: their ``transition_prob`` gives 0.2 / 5 to each
non-intended adjacent cell and leaves the rest on the current cell.

Initial state. Every episode starts on the layout's start cell: the initial-state
variance is zero ("low initial-state variance", as in the paper). ``reset(seed=...)``
seeds only the slips.

The exact transition model is :meth:`GridWorld.tabular_model` (vectorised arrays) and
:attr:`GridWorld.P` (the Gymnasium toy-text table), so the tabular supervisor and the theory
module compute on the same MDP that ``step`` samples from.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from functools import cached_property
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dartil.batch_random import CoinPlan, supports
from dartil.envs.lockstep import BatchStep, StepError
from dartil.mdp import TabularModel
from dartil.validation import any_out_of_range, count, out_of_range, positive_int, probability

__all__ = ["ACTIONS", "GridWorld"]

#: Action names, by index.
ACTIONS = ("Left", "Right", "Forward", "Backward", "Stay")
# (dx, dy) of each action.
_MOVES = np.array([(-1, 0), (1, 0), (0, 1), (0, -1), (0, 0)], dtype=np.int64)

BLANK, PENALTY, GOAL = 0, 1, 2

#: The variants of the layout rule and of the slip model: the paper's text, the authors' code.
VARIANTS = ("paper", "authors")
STAY = ACTIONS.index("Stay")


class GridWorld(gym.Env):
    """The paper's 30 x 30 Grid World as a Gymnasium environment (see the module docs).

    Args:
        size: the side of the square grid.
        layout_seed: seed of the layout (start, goal and penalty states).
        penalty_probability: probability that a cell is a penalty state.
        slip_probability: probability of not landing on the intended outcome (default
            0.16 for ``slip="paper"``, 0.2 for ``slip="authors"``).
        layout: ``"paper"`` (the rule above) or ``"authors"`` (start (0, 0), uniform goal).
        slip: ``"paper"`` (the other adjacent states, uniformly) or ``"authors"``.
        horizon: T, the number of steps of every episode.
        goal_reward, penalty_reward, blank_reward: reward for each step spent on such a cell.
        render_mode: ``"ansi"`` (text) or ``"rgb_array"`` (an image), or None.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["ansi", "rgb_array"], "render_fps": 8}
    #: The actions' names, by index.
    action_names: ClassVar[tuple[str, ...]] = ACTIONS

    def __init__(
        self,
        size: int = 30,
        layout_seed: int = 0,
        penalty_probability: float = 0.08,
        slip_probability: float | None = None,
        horizon: int = 70,
        goal_reward: float = 10.0,
        penalty_reward: float = -10.0,
        blank_reward: float = -0.02,
        render_mode: str | None = None,
        layout: str = "paper",
        slip: str = "paper",
    ) -> None:
        for name, value in (("layout", layout), ("slip", slip)):
            if value not in VARIANTS:
                raise ValueError(f"{name} must be one of {VARIANTS}, got {value!r}")
        self.layout, self.slip = layout, slip
        if slip_probability is None:
            slip_probability = 0.2 if slip == "authors" else 0.16
        count("size", size, minimum=2)
        positive_int("horizon", horizon)
        probability("penalty_probability", penalty_probability)
        probability("slip_probability", slip_probability)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.size = int(size)
        self.layout_seed = count("layout_seed", layout_seed, 0)
        self.penalty_probability = float(penalty_probability)
        self.slip_probability = float(slip_probability)
        self.horizon = int(horizon)
        self.render_mode = render_mode
        self._cell_rewards = np.array([blank_reward, penalty_reward, goal_reward], dtype=float)

        self.cells, self.start, self.goal = self._draw_layout(np.random.default_rng(layout_seed))
        self.observation_space = spaces.MultiDiscrete([self.size, self.size])
        self.action_space = spaces.Discrete(len(ACTIONS))
        #: The current state index (``y * size + x``), as in Gymnasium's toy-text envs.
        self.s = self.state_index(*self.start)
        self.t = 0

    # -- layout and model -------------------------------------------------------------------
    def _draw_layout(self, rng: np.random.Generator) -> tuple[np.ndarray, tuple, tuple]:
        n = self.size
        if self.layout == "authors":
            start = (0, 0)
            other = int(rng.integers(n * n - 1)) + 1  # any cell but the start, uniformly
            goal = (other % n, other // n)
            return self._with_penalties(rng, start, goal)
        start = (int(rng.integers(n)), int(rng.integers(n)))
        xs, ys = np.meshgrid(np.arange(n), np.arange(n), indexing="xy")
        distance = np.abs(xs - start[0]) + np.abs(ys - start[1])
        low = max(1, min(n // 2, self.horizon // 2))
        high = max(low, self.horizon // 2)
        candidates = np.argwhere((distance >= low) & (distance <= high))  # rows of (y, x)
        gy, gx = candidates[rng.integers(len(candidates))]
        return self._with_penalties(rng, start, (int(gx), int(gy)))

    def _with_penalties(self, rng: np.random.Generator, start: tuple, goal: tuple):
        n = self.size
        cells = np.where(rng.random((n, n)) < self.penalty_probability, PENALTY, BLANK)
        cells[start[1], start[0]] = BLANK
        cells[goal[1], goal[0]] = GOAL
        return cells.astype(np.int8), start, goal

    def state_index(self, x: int | np.ndarray, y: int | np.ndarray) -> int | np.ndarray:
        """The state index of cell ``(x, y)`` (or of arrays of cells)."""
        index = np.asarray(y, dtype=np.int64) * self.size + np.asarray(x, dtype=np.int64)
        return int(index) if index.ndim == 0 else index

    def state_coordinates(self, s: int | np.ndarray) -> np.ndarray:
        """The ``(x, y)`` cell(s) of state index(es) ``s``, shape ``(..., 2)``."""
        s = np.asarray(s)
        return np.stack([s % self.size, s // self.size], axis=-1)

    @property
    def n_states(self) -> int:
        return self.size * self.size

    @cached_property
    def _outcomes(self) -> np.ndarray:
        """``(S, 5)``: the state each executed action leads to, walls clipped."""
        xy = self.state_coordinates(np.arange(self.n_states))
        moved = np.clip(xy[:, None, :] + _MOVES[None, :, :], 0, self.size - 1)
        return moved[..., 1] * self.size + moved[..., 0]

    @cached_property
    def state_rewards(self) -> np.ndarray:
        """``(S,)``: the reward of entering each state."""
        return self._cell_rewards[self.cells.ravel()]

    @cached_property
    def _slip_targets(self) -> tuple[np.ndarray, np.ndarray]:
        """The adjacent states other than the intended one, per (state, action).

        Returns ``targets`` ``(S, 5, 4)`` (padded with the intended state) and ``counts``
        ``(S, 5)``, the number of real targets.
        """
        outcomes = self._outcomes  # (S, 5)
        n_actions = outcomes.shape[1]
        # Outcome k is a distinct adjacent state if no earlier action leads to the same cell.
        earlier = np.tril(np.ones((n_actions, n_actions), dtype=bool), k=-1)
        same = outcomes[:, :, None] == outcomes[:, None, :]  # (S, k, j)
        distinct = ~np.any(same & earlier[None], axis=2)  # (S, k)
        # For intended action a: the distinct outcomes other than a's own cell.
        valid = distinct[:, None, :] & (outcomes[:, None, :] != outcomes[:, :, None])
        order = np.argsort(~valid, axis=2, kind="stable")[:, :, : n_actions - 1]
        targets = np.take_along_axis(np.broadcast_to(outcomes[:, None, :], valid.shape), order, 2)
        counts = valid.sum(axis=2)
        # Pad unused slots with the intended cell (they carry probability 0).
        slots = np.arange(n_actions - 1)[None, None, :]
        targets = np.where(slots < counts[:, :, None], targets, outcomes[:, :, None])
        return targets, counts

    def tabular_model(self) -> TabularModel:
        """The exact model; outcome 0 is the intended cell, outcomes 1.. the slips."""
        next_states, probabilities = (
            self._authors_slips() if self.slip == "authors" else self._paper_slips()
        )
        initial = np.zeros(self.n_states)
        initial[self.state_index(*self.start)] = 1.0
        return TabularModel(
            next_states=next_states,
            probabilities=probabilities,
            rewards=self.state_rewards[next_states],
            terminal=np.zeros_like(next_states, dtype=bool),
            initial_distribution=initial,
        )

    def _authors_slips(self) -> tuple[np.ndarray, np.ndarray]:
        """Outcomes ``(S, 5, 6)``: the intended action's, each other action's, and Stay's."""
        outcomes = self._outcomes  # (S, 5)
        n_actions = outcomes.shape[1]
        others = np.array([[b for b in range(n_actions) if b != a] for a in range(n_actions)])
        stay = np.broadcast_to(outcomes[:, STAY, None, None], (*outcomes.shape, 1))
        next_states = np.concatenate([outcomes[:, :, None], outcomes[:, others], stay], axis=2)
        share = self.slip_probability / n_actions
        probabilities = np.full(next_states.shape, share)
        probabilities[:, :, 0] = 1.0 - self.slip_probability
        return next_states, probabilities

    def _paper_slips(self) -> tuple[np.ndarray, np.ndarray]:
        targets, counts = self._slip_targets
        next_states = np.concatenate([self._outcomes[:, :, None], targets], axis=2)
        slots = np.arange(targets.shape[2])[None, None, :]
        slip = np.where(slots < counts[:, :, None], self.slip_probability / counts[:, :, None], 0.0)
        probabilities = np.concatenate(
            [np.full((*counts.shape, 1), 1.0 - self.slip_probability), slip], axis=2
        )
        return next_states, probabilities

    @cached_property
    def _authors_model(self) -> tuple[np.ndarray, np.ndarray]:
        return self._authors_slips()

    @cached_property
    def P(self) -> dict[int, dict[int, list[tuple[float, int, float, bool]]]]:
        """The Gymnasium toy-text table ``P[s][a] = [(probability, next state, reward, done)]``.

        Outcomes that land on the same state are merged.
        """
        model = self.tabular_model()
        table: dict[int, dict[int, list[tuple[float, int, float, bool]]]] = {}
        for s in range(self.n_states):
            table[s] = {}
            for a in range(len(ACTIONS)):
                merged: dict[int, float] = {}
                for s_next, p in zip(
                    model.next_states[s, a], model.probabilities[s, a], strict=True
                ):
                    merged[int(s_next)] = merged.get(int(s_next), 0.0) + float(p)
                table[s][a] = [
                    (p, s_next, float(self.state_rewards[s_next]), False)
                    for s_next, p in merged.items()
                ]
        return table

    # -- Gymnasium API ----------------------------------------------------------------------
    def _observation(self) -> np.ndarray:
        return np.array([self.s % self.size, self.s // self.size], dtype=np.int64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        x, y = self.start
        self.s = int(y) * self.size + int(x)  # (state_index, without numpy: once per episode)
        self.t = 0
        return self._observation(), {"state": self.s}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        # operator.index accepts Python and numpy integers (what Discrete.contains does)
        # at a fraction of its cost per step.
        try:
            checked = operator.index(action)
        except TypeError:
            checked = -1
        if not 0 <= checked < len(ACTIONS):
            raise ValueError(_bad_action(action))
        action = checked
        slipped = bool(self.np_random.random() < self.slip_probability)
        if slipped and self.slip == "authors":
            # One of the five other outcomes (the other actions' and Stay's), uniformly.
            next_states, _ = self._authors_model
            self.s = int(next_states[self.s, action, 1 + self.np_random.integers(5)])
        elif slipped:
            targets, counts = self._slip_targets
            choice = int(self.np_random.integers(counts[self.s, action]))
            self.s = int(targets[self.s, action, choice])
        else:
            self.s = int(self._outcomes[self.s, action])
        self.t += 1
        reward = float(self.state_rewards[self.s])
        truncated = self.t >= self.horizon
        return self._observation(), reward, False, truncated, {"state": self.s, "slipped": slipped}

    @classmethod
    def batch_stepper(cls, envs: list[GridWorld], steps: int) -> _GridBatch | None:
        """Step ``envs`` together for up to ``steps`` steps (:mod:`dartil.envs.lockstep`):
        the same histories, bit for bit.

        None unless they are plain ``GridWorld`` steps (a subclass that overrides
        ``step``, ``reset`` or ``_observation`` steps by its own code), share one grid
        (size, cells, slips, horizon and rewards), and each has its own PCG64 generator
        (:mod:`dartil.batch_random` reproduces their draws).
        """
        first = envs[0]
        for kind in {type(env) for env in envs}:
            for method in ("step", "reset", "_observation", "state_rewards"):
                if getattr(kind, method) is not getattr(GridWorld, method):
                    return None
        generators = [env.np_random for env in envs]
        if not supports(generators) or len({id(g) for g in generators}) < len(envs):
            return None
        key, cells = first._batch_key(), first.cells.tobytes()
        for env in envs:
            if env._batch_key() != key or env.cells.tobytes() != cells:
                return None
        return _GridBatch.of(envs, steps)

    @cached_property
    def _lockstep_tables(self) -> _Tables:
        """The step's tables flattened over (state, action), for :class:`_GridBatch`."""
        if self.slip == "authors":
            slips, choices = self._authors_model[0][:, :, 1:], None
            ks = [len(ACTIONS)]
        else:
            slips, counts = self._slip_targets
            choices, ks = counts.ravel().astype(np.uint64), np.unique(counts).tolist()
        return _Tables(
            outcomes=self._outcomes.ravel(),
            slips=slips.reshape(-1, slips.shape[2]),
            choices=choices,
            ks=ks,
            coordinates=self.state_coordinates(np.arange(self.n_states)),
        )

    def _batch_key(self) -> tuple:
        return (
            self.size,
            self.start,
            self.slip,
            self.slip_probability,
            self.horizon,
            tuple(self._cell_rewards),
        )

    def render(self) -> str | np.ndarray | None:
        if self.render_mode == "ansi":
            glyphs = np.array([".", "x", "G"])[self.cells]
            glyphs[self.start[1], self.start[0]] = "S"
            x, y = self._observation()
            glyphs[y, x] = "A"
            # Row y = size - 1 on top, so "Forward" (y + 1) points up.
            return "\n".join("".join(row) for row in glyphs[::-1]) + "\n"
        if self.render_mode == "rgb_array":
            palette = np.array([[235, 235, 235], [200, 40, 40], [40, 170, 60]], dtype=np.uint8)
            image = palette[self.cells]
            x, y = self._observation()
            image[y, x] = (30, 60, 200)
            cell = 8
            return np.kron(image[::-1], np.ones((cell, cell, 1), dtype=np.uint8))
        return None


@dataclass(frozen=True)
class _Tables:
    outcomes: np.ndarray  # (S * A,) the intended outcome
    slips: np.ndarray  # (S * A, B) the slip targets
    choices: np.ndarray | None  # (S * A,) how many targets (None: always 5)
    ks: list[int]  # every number of targets that occurs
    coordinates: np.ndarray  # (S, 2) each state's observation

    @cached_property
    def levels(self) -> int:
        """The codes of :meth:`dartil.batch_random.CoinPlan.codes` the table is read with:
        the least common multiple of the ks (12 for the paper's 2, 3 and 4 targets)."""
        return math.lcm(*self.ks)

    @cached_property
    def by_code(self) -> np.ndarray:
        """The next state of (pair, code) at ``pair * (levels + 1) + code``: code
        ``levels`` the intended outcome (tails), a smaller code the slip target that
        ``integers(k)`` picks, ``code // (levels // k)``."""
        k = np.full(len(self.outcomes), 5) if self.choices is None else self.choices
        choice = np.arange(self.levels)[None, :] // (self.levels // k.astype(np.int64))[:, None]
        slips = np.take_along_axis(self.slips, choice, axis=1)
        return np.ascontiguousarray(np.concatenate([slips, self.outcomes[:, None]], axis=1).ravel())


class _GridBatch:
    """Grid Worlds of one grid stepped together (:meth:`GridWorld.batch_stepper`).

    Each step is :meth:`GridWorld.step` for all rows at once: the slip coin
    ``np_random.random()``, then for the rows that slip ``np_random.integers(...)``, both
    worked out ahead from each env's own generator (:class:`dartil.batch_random.CoinPlan`).
    The envs' ``s`` and ``t`` are written back after every step (supervisors read them).
    """

    def __init__(self, envs: list[GridWorld], plan: CoinPlan) -> None:
        self.envs, self.grid, self.plan = envs, envs[0], plan
        self.tables = envs[0]._lockstep_tables
        self.codes = plan.codes(self.tables.levels)  # (rows, steps)
        self.codes_by_step = np.ascontiguousarray(self.codes.T)
        self.states = np.array([env.s for env in envs], dtype=np.int64)
        self.times = np.array([env.t for env in envs], dtype=np.int64)
        self.taken = np.zeros(len(envs), dtype=np.int64)  # steps since the plan began
        # While every row has been stepped at every step: how many steps (else None).
        self.together: int | None = 0
        self.check_actions = True  # (False once the caller vouches for them)

    @classmethod
    def of(cls, envs: list[GridWorld], steps: int) -> _GridBatch | None:
        grid = envs[0]
        # Past its horizon an episode is over: no env needs more draws than that.
        steps = max(0, min(steps, grid.horizon - min(env.t for env in envs)))
        plan = CoinPlan([env.np_random for env in envs], steps, grid.slip_probability)
        if plan.rejects(grid._lockstep_tables.ks):  # numpy would redraw (p < 1e-9)
            plan.leave([0] * len(envs))
            return None  # so these envs step one at a time
        return cls(envs, plan)

    def assume_valid(self, space: gym.Space) -> None:
        """The caller's actions are valid members of ``space`` (:mod:`dartil.envs.lockstep`):
        if that is the Grid World's own action space, each step's check is skipped."""
        self.check_actions = space != self.grid.action_space

    def _checked(self, rows: np.ndarray, actions) -> np.ndarray:
        """The actions as integers, or a StepError naming the first row with a bad one."""
        actions = np.asarray(actions)
        if actions.shape != rows.shape:
            raise StepError(0, ValueError(f"{len(rows)} actions expected, got {actions!r}"))
        if actions.dtype.kind not in "iub":
            raise StepError(0, ValueError(_bad_action(actions[0].item())))
        actions = actions.astype(np.int64, copy=False)
        if any_out_of_range(actions, _N_ACTIONS):
            row = int(np.argmax(out_of_range(actions, _N_ACTIONS)))
            raise StepError(row, ValueError(_bad_action(actions[row].item())))
        return actions

    def step(self, rows: np.ndarray, actions) -> BatchStep:
        grid, plan, tables = self.grid, self.plan, self.tables
        if self.check_actions:
            actions = self._checked(rows, actions)
        everyone = len(rows) == len(self.envs)  # (rows are distinct indices)
        if everyone and self.together is not None:
            # Every row, all at the same step so far: columns, not gathers.
            t = self.together
            if t >= plan.heads.shape[1]:
                raise StepError(0, _past_horizon())
            states, slipped, codes = self.states, plan.heads_by_step[t], self.codes_by_step[t]
        else:
            self.together = None
            taken = self.taken[rows]
            if taken.max(initial=0) >= plan.heads.shape[1]:
                raise StepError(int(np.argmax(taken >= plan.heads.shape[1])), _past_horizon())
            states, slipped = self.states[rows], plan.heads[rows, taken]
            codes = self.codes[rows, taken]
        # The coin and the slip's choice are in the code: one lookup gives the next state.
        pairs = states * len(ACTIONS) + actions
        next_states = tables.by_code.take(pairs * (tables.levels + 1) + codes)
        if everyone:
            self.states, self.times = next_states, self.times + 1
            self.taken += 1
            times = self.times
            if self.together is not None:
                self.together += 1
        else:
            # A copy: an earlier step's returned states may be this very array.
            self.states = self.states.copy()
            self.states[rows] = next_states
            self.taken[rows] += 1
            times = self.times[rows] + 1
            self.times[rows] = times
        envs = self.envs if everyone else [self.envs[i] for i in rows.tolist()]
        for env, state, t in zip(envs, next_states.tolist(), times.tolist(), strict=True):
            env.s, env.t = state, t
        return BatchStep(
            tables.coordinates.take(next_states, axis=0),
            grid.state_rewards.take(next_states),
            np.zeros(len(rows), dtype=bool),
            times >= grid.horizon,
            {"state": next_states, "slipped": slipped},
        )

    def close(self) -> None:
        self.plan.leave(self.taken)


def _past_horizon() -> RuntimeError:
    return RuntimeError("stepped past its horizon without a reset")


_N_ACTIONS = np.uint64(len(ACTIONS))


def _bad_action(action) -> str:
    return f"action must be an integer in [0, {len(ACTIONS)}), got {action!r}"
