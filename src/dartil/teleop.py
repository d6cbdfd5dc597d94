"""Demonstrating by hand: a human at the keyboard as the supervisor, with DART's noise.

The :class:`KeyboardSupervisor` shows the episode in a pygame window and turns the keys
held at each step into the human's command, through a :class:`KeyMap`. :func:`teleop`
collects demonstrations one episode at a time with noise injected into what the command
executes (eps-greedy for discrete actions, Gaussian for continuous ones: DART's
off-policy promise, the supervisor never labelling the learner's states afterwards), the
label being the human's command. Each finished episode is saved at once (atomically), so
a closed window or a Ctrl-C loses nothing already demonstrated: either ends the episode
in progress (kept, as truncated) and stops collecting. The learner is then fit on the
demonstrations and its rollout shown.

Key maps (:data:`KEY_MAPS`):

- ``driving`` (``dartil/Driving-v0``, steering in {-30, -15, 0, 15, 30} degrees; the road
  runs to the right, so up the screen is the car's left): no key 0 degrees; Left or Up
  +15 (left); Right or Down -15 (right); with Shift held, +-30.
- ``lunar`` (continuous LunarLander, ``[main, lateral]``): Up fires the main engine
  (main +1, else -1: off); Left fires the left engine (lateral -1), Right the right one
  (lateral +1).

The noise level is fixed over a session: DART's update estimates the learner's loss on
rollouts the supervisor labels, which for a human means further demonstrations (run
``dartil teleop`` again with the eps or Sigma the last run's learner suggests).

Headless use (tests, CI): ``SDL_VIDEODRIVER=dummy`` and a ``script``, a list with the keys
held at each step (key names as pygame spells them: ``"up"``, ``"left shift"``), posted as
key events through pygame's own event queue; when the script runs out the window closes.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from dartil.data import Dataset
from dartil.learners import fit_learner
from dartil.methods import Behavior
from dartil.noise import Noise
from dartil.rollout import Purpose, RolloutRequest, collect, episode_seeds

__all__ = ["KEY_MAPS", "KeyMap", "KeyboardSupervisor", "TeleopResult", "teleop"]


@dataclass(frozen=True)
class KeyMap:
    """How the keys held at a step become a command.

    Attributes:
        name: the map's name in :data:`KEY_MAPS`.
        command: ``command(held)`` -> the action, from the set of held key names.
        help: one line telling the human which key does what.
        action_space: the actions its commands are (an env must have this space).
    """

    name: str
    command: Callable[[frozenset[str]], Any]
    help: str
    action_space: gym.Space | None = None

    def check(self, space: gym.Space) -> None:
        """A ValueError unless the env's action ``space`` is the one this map commands."""
        wanted = self.action_space
        if wanted is None:
            return
        same = type(space) is type(wanted) and getattr(space, "n", None) == getattr(
            wanted, "n", None
        )
        if not same or getattr(space, "shape", None) != getattr(wanted, "shape", None):
            raise ValueError(
                f"the {self.name} key map commands actions of {wanted}; the env's action "
                f"space is {space}"
            )


def _shift(held: frozenset[str]) -> bool:
    return "left shift" in held or "right shift" in held


def _driving_command(held: frozenset[str]) -> int:
    # Indices into STEERING_DEGREES = (-30, -15, 0, 15, 30).
    left = "left" in held or "up" in held
    right = "right" in held or "down" in held
    if left == right:
        return 2
    if left:
        return 4 if _shift(held) else 3
    return 0 if _shift(held) else 1


def _lunar_command(held: frozenset[str]) -> np.ndarray:
    main = 1.0 if "up" in held else -1.0
    lateral = ("right" in held) - ("left" in held)
    return np.array([main, float(lateral)], dtype=np.float32)


KEY_MAPS: dict[str, KeyMap] = {
    "driving": KeyMap(
        "driving",
        _driving_command,
        "Left/Up: steer left 15 deg, Right/Down: right 15 deg, with Shift 30 deg",
        gym.spaces.Discrete(5),
    ),
    "lunar": KeyMap(
        "lunar",
        _lunar_command,
        "Up: main engine, Left: left engine, Right: right engine",
        gym.spaces.Box(-1.0, 1.0, (2,), np.float32),
    ),
}


def _check_key_names(script: list[list[str]]) -> None:
    """Every key a script holds is one pygame knows (named with its step)."""
    import warnings

    import pygame

    for step, keys in enumerate(script):
        for name in keys:
            try:
                with warnings.catch_warnings():  # (its names need no display)
                    warnings.simplefilter("ignore")
                    pygame.key.key_code(name)
            except ValueError:
                raise ValueError(
                    f"script step {step}: unknown key name {name!r} (pygame's names: 'up', "
                    "'left shift', 'a', ...)"
                ) from None


class KeyboardSupervisor:
    """A human's keyboard commands as the supervisor, one episode at a time.

    Args:
        key_map: a :class:`KeyMap` or a name in :data:`KEY_MAPS`.
        fps: steps per second shown (the pace of the demonstration); 0 runs unpaced.
        scale: window pixels per image pixel.
        script: keys held at each step, for headless runs (see the module docs).
        takeover_key: the key a person holds to take over from the learner in a takeover
            session (:func:`teleop` with ``takeover=True``; HG-DAgger's human gate).
    """

    def __init__(
        self,
        key_map: KeyMap | str = "driving",
        fps: float = 10.0,
        scale: int = 3,
        script: Sequence[Sequence[str]] | None = None,
        takeover_key: str = "space",
    ) -> None:
        if isinstance(key_map, str):
            if key_map not in KEY_MAPS:
                raise ValueError(f"key_map must be one of {sorted(KEY_MAPS)}, got {key_map!r}")
            key_map = KEY_MAPS[key_map]
        self.key_map, self.fps, self.scale = key_map, float(fps), int(scale)
        self.takeover_key = takeover_key
        self.script = None if script is None else [list(step) for step in script]
        if self.script is not None:
            _check_key_names(self.script)
        self.keys_down: set[str] = set()
        self.closed = False
        self.watching = False  # showing the learner: no commands asked
        self.episode = -1
        self._screen = None
        self._clock = None

    # -- the supervisor protocol ------------------------------------------------------
    def episode_start(self, episode: int, env: gym.Env, seed: int) -> None:
        self.episode = episode

    def act(self, observations, envs: Sequence[gym.Env]) -> np.ndarray:
        if len(envs) != 1:
            raise ValueError(
                f"a human demonstrates one episode at a time, got a batch of {len(envs)}: "
                "use `dartil teleop` (or batches of one episode)"
            )
        quit = False
        if not self.closed:
            self._show(observations[0], envs[0])
            quit = self._read_keys()
        # On the step the window closes, the keys still held are the human's last command.
        command = np.asarray([self.key_map.command(frozenset(self.keys_down))])
        if quit:
            self.close()
        return command

    def takes_over(self, observations, envs: Sequence[gym.Env]) -> np.ndarray:
        """Whether the person holds the take-over key at this step (read by :meth:`act`,
        which the rollout asks first): :class:`dartil.gates.PersonGate`'s hook."""
        return np.asarray([self.takeover_key in self.keys_down and not self.closed])

    # -- the window -------------------------------------------------------------------
    def _pygame(self):
        import pygame

        if self._screen is None and not self.closed:
            pygame.display.init()
            pygame.display.set_caption(f"dartil teleop: {self.key_map.help}")
            self._clock = pygame.time.Clock()
        return pygame

    def _frame(self, observation, env: gym.Env) -> np.ndarray:
        """An RGB image of the state: the env's render, or an image observation."""
        frame = env.render() if getattr(env, "render_mode", None) == "rgb_array" else None
        if frame is None:
            frame = np.asarray(observation)
            if frame.ndim != 2 and not (frame.ndim == 3 and frame.shape[2] in (1, 3)):
                frame = np.zeros((120, 160), dtype=np.uint8)  # nothing to draw: a blank
        frame = np.asarray(frame, dtype=np.uint8)
        if frame.ndim == 2:
            frame = np.repeat(frame[:, :, None], 3, axis=2)
        return np.repeat(np.repeat(frame, self.scale, axis=0), self.scale, axis=1)

    def _show(self, observation, env: gym.Env) -> None:
        pygame = self._pygame()
        frame = self._frame(observation, env)
        height, width = frame.shape[:2]
        if self._screen is None or self._screen.get_size() != (width, height):
            self._screen = pygame.display.set_mode((width, height))
        # pygame surfaces are (width, height): the image transposed.
        pygame.surfarray.blit_array(self._screen, frame.transpose(1, 0, 2))
        pygame.display.flip()
        if self.fps > 0 and self.script is None:
            self._clock.tick(self.fps)

    def _read_keys(self) -> bool:
        """Update the held keys from the window's events; whether it was closed."""
        pygame = self._pygame()
        if self.script is not None and not self.watching:
            self._post_script_step(pygame)
        for event in pygame.event.get():
            if event.type == pygame.QUIT:
                return True
            if event.type in (pygame.KEYDOWN, pygame.KEYUP):
                name = pygame.key.name(event.key)
                if event.type == pygame.KEYDOWN:
                    self.keys_down.add(name)
                else:
                    self.keys_down.discard(name)
        return False

    def _post_script_step(self, pygame) -> None:
        """The scripted keys of this step, as key events in pygame's queue."""
        if not self.script:  # the script is over: the window closes, keys still held
            pygame.event.post(pygame.event.Event(pygame.QUIT))
            return
        wanted = set(self.script.pop(0))
        for name in sorted(self.keys_down - wanted):
            pygame.event.post(pygame.event.Event(pygame.KEYUP, key=pygame.key.key_code(name)))
        for name in sorted(wanted - self.keys_down):
            pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.key.key_code(name)))

    def close(self) -> None:
        """Close the window; the episode in progress ends at its next step."""
        if self._screen is not None:
            import pygame

            pygame.display.quit()
        self.closed = True
        self._screen = None
        self.keys_down.clear()


class _EndOnClose(gym.Wrapper):
    """Truncates the episode once the human has closed the window (or pressed Ctrl-C)."""

    def __init__(self, env: gym.Env, keyboard: KeyboardSupervisor) -> None:
        super().__init__(env)
        self.keyboard = keyboard

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated or self.keyboard.closed, info


@dataclass(frozen=True)
class TeleopResult:
    """What a session collected and learned.

    Attributes:
        data: the demonstrations (also in ``path``).
        path: the dataset file, saved after every episode.
        learner: the learner fit on them (None if nothing was collected).
        rollout_return: the return of the learner's rollout shown after (None if not shown).
        closed: whether the window was closed (or Ctrl-C pressed) before the last episode.
        takeovers: a takeover session's takeovers (0 otherwise).
    """

    data: Dataset
    path: Path
    learner: Any
    rollout_return: float | None
    closed: bool
    takeovers: int = 0


def teleop(
    make_env: Callable[[], gym.Env],
    keyboard: KeyboardSupervisor,
    noise: Noise | None,
    *,
    episodes: int,
    out: str | Path,
    learner: Any = None,
    seed: int = 0,
    show_rollout: bool = True,
    append: bool = False,
    takeover: bool = False,
) -> TeleopResult:
    """Collect ``episodes`` demonstrations by hand with ``noise``, saving each; then fit
    ``learner`` (on every demonstration in ``out``) and show its rollout (see the module
    docs).

    An existing ``out`` is refused (it may hold another session's demonstrations) unless
    ``append``: the new episodes then follow its episodes, with the next seeds of ``seed``
    (a session that goes on, at the same ``seed``, gets new starting states).

    With ``takeover`` (HG-DAgger with a person, Kelly et al. 2019): the learner, fitted on
    the demonstrations already in ``out`` (which must exist; the session adds to it),
    drives while the person watches, and they hold the keyboard's ``takeover_key`` to take
    over. Only their segments are kept, with ``noise`` on what they command (LazyDAgger's
    noise during interventions), as the next iteration of ``out``; the learner is refit
    after every episode.
    """
    from dartil.data.source import env_source
    from dartil.envs.probe import horizon_of
    from dartil.validation import positive_int

    positive_int("episodes", episodes)
    out = Path(out)
    if out.is_dir():
        raise IsADirectoryError(f"out {str(out)!r} is a directory; give a file name")
    if takeover:
        _check_takeover(out, learner)
        append = True
    if out.exists() and not append:
        raise FileExistsError(
            f"out {str(out)!r} exists (demonstrations of an earlier session?): append to it "
            "(append=True, --append) or give another file"
        )
    earlier = Dataset.load(out, observations="memory") if out.exists() else Dataset()
    env = _EndOnClose(make_env(), keyboard)
    try:
        horizon, space = horizon_of(env), env.action_space
        keyboard.key_map.check(space)
        source = env_source(env)
        if len(earlier):
            _check_earlier(earlier, env, out, source)
        if earlier.source is None:  # (its file then names the env)
            earlier.source = source
        bound = None if noise is None else noise.bind(space)
        session = _Session(episodes, out, seed, earlier)
        takeovers = 0
        if takeover:
            data, takeovers = _take_over(env, keyboard, bound, horizon, session, learner)
        else:
            data = _demonstrate(env, keyboard, Behavior(1.0, bound), horizon, session)
        closed = keyboard.closed
        fitted = rollout_return = None
        if learner is not None and len(data):
            fitted = fit_learner(learner, data.observations, data.labels, seed)
            if show_rollout and not keyboard.closed:
                rollout_return = _show_learner(env, keyboard, fitted, horizon, space, seed)
    finally:  # the window and the env, whatever happened
        keyboard.close()
        env.close()
    return TeleopResult(data, out, fitted, rollout_return, closed, takeovers)


def _check_takeover(out: Path, learner) -> None:
    if learner is None:
        raise ValueError("a takeover session needs a learner to drive (learner=, --learner)")
    if not out.exists():
        raise FileNotFoundError(
            f"a takeover session needs demonstrations to fit the learner first: {str(out)!r} "
            "does not exist (run `dartil teleop` without --takeover to make it)"
        )


def _take_over(env, keyboard, noise, horizon: int, session: _Session, learner):
    """A takeover session: per episode the learner (refit on everything so far) drives
    and the person's segments join the data, as iteration ``last + 1`` of ``out``; the
    data and the takeovers."""
    from dartil.gates import PersonGate
    from dartil.rollout import Actor

    data = session.earlier
    if not len(data):
        raise ValueError(f"{str(session.out)!r} holds no steps to fit the learner on")
    iteration = int(np.max(data.episode_iteration)) + 1
    behavior = Behavior(0.0, noise, gate=PersonGate())
    levels = {"beta": 0.0, **behavior.levels}
    space, takeovers = env.action_space, 0
    with _ctrl_c_closes(keyboard):
        for k in range(session.episodes):
            if keyboard.closed:
                break
            fitted = fit_learner(learner, data.observations, data.labels, session.seed)
            seeds = episode_seeds(session.seed, iteration, Purpose.TRAIN, 1, start=k)
            request = RolloutRequest(
                seeds, behavior, horizon, space, learner=fitted, episode_ids=np.array([k])
            )
            batch = collect([env], keyboard, request)
            takeovers += int(batch.interventions.sum())
            data.add(batch.steps_of(batch.actors == Actor.SUPERVISOR), iteration, levels, k)
            data.save(session.out)  # after every episode: nothing demonstrated is lost
    return data, takeovers


def _check_earlier(earlier: Dataset, env: gym.Env, out: Path, source: dict | None) -> None:
    """The demonstrations to append to are of this env, whose ``source`` is given (as
    ``initial_data`` is checked): else nothing is collected and ``out`` is left as it is."""
    try:
        earlier.check_fits(env.observation_space, env.action_space, whose="its", source=source)
    except ValueError as error:
        raise ValueError(
            f"out {str(out)!r} holds demonstrations of another env or setting ({error}); "
            "append to a session of the same env, or give another file"
        ) from None


@dataclass(frozen=True)
class _Session:
    """What one teleoperation session adds to: ``episodes`` more, saved to ``out``, after
    the ``earlier`` ones (empty, or ``out``'s own when appending)."""

    episodes: int
    out: Path
    seed: int
    earlier: Dataset

    @property
    def first(self) -> int:
        """The number of the session's first episode (at iteration 0, teleop's)."""
        numbers = self.earlier.episode_index[self.earlier.episode_iteration == 0]
        return int(numbers.max()) + 1 if len(numbers) else 0


def _demonstrate(env, keyboard, behavior: Behavior, horizon: int, session: _Session):
    """The demonstrations, one episode at a time, each saved to ``out`` (after the
    earlier ones) as it ends."""
    space = env.action_space
    levels = {"beta": 1.0, **behavior.levels}
    data = session.earlier
    with _ctrl_c_closes(keyboard):
        for k in range(session.first, session.first + session.episodes):
            if keyboard.closed:
                break
            seeds = episode_seeds(session.seed, 0, Purpose.TRAIN, 1, start=k)
            request = RolloutRequest(seeds, behavior, horizon, space, episode_ids=np.array([k]))
            data.add(collect([env], keyboard, request), 0, levels, first_episode=k)
            data.save(session.out)  # after every episode: nothing demonstrated is lost
    return data


def _show_learner(env, keyboard, fitted, horizon, space, seed) -> float:
    """One rollout of the learner alone, shown in the window."""
    keyboard.watching = True
    seeds = episode_seeds(seed, 0, Purpose.EVALUATE, 1)
    request = RolloutRequest(
        seeds, Behavior(beta=0.0), horizon, space, learner=fitted, record=False
    )
    return float(collect([env], keyboard, request).returns[0])


class _ctrl_c_closes:
    """While collecting, the first Ctrl-C closes the window (the episode ends and is
    saved), a second one interrupts."""

    def __init__(self, keyboard: KeyboardSupervisor) -> None:
        self.keyboard = keyboard
        self.previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame):
        if self.keyboard.closed:
            raise KeyboardInterrupt
        self.keyboard.closed = True

    def __exit__(self, *exc) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGINT, self.previous)
