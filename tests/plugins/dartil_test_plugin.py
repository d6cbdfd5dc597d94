"""A plugin as a user would write one: a CartPole controller, a stateful supervisor, and
an env with Dict observations registered together with its supervisor."""

import gymnasium as gym
import numpy as np

import dartil


def balance(observations, envs):
    """Push the cart towards the side the pole falls to (angle plus angular velocity)."""
    observations = np.asarray(observations)
    return (observations[:, 2] + observations[:, 3] > 0).astype(np.int64)


class Hysteresis:
    """A stateful controller: it keeps its last push per episode (its env), changing it
    only when the pole leans past a margin; the state starts afresh at every reset."""

    def __init__(self, margin: float = 0.02):
        self.margin = margin
        self.last = {}
        self.resets = 0

    def episode_start(self, episode, env, seed):
        self.last[id(env)] = int(episode) % 2  # depends on the episode: a wrong reset shows
        self.resets += 1

    def act(self, observations, envs):
        lean = observations[:, 2] + observations[:, 3]
        actions = []
        for env, value in zip(envs, lean, strict=True):
            if abs(value) > self.margin:
                self.last[id(env)] = int(value > 0)
            actions.append(self.last[id(env)])
        return np.array(actions)


class DictCartPole(gym.ObservationWrapper):
    """CartPole with its state split into a Dict: the cart and the pole."""

    def __init__(self, env):
        super().__init__(env)
        box = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.observation_space = gym.spaces.Dict({"cart": box, "pole": box})

    def observation(self, observation):
        return {"cart": observation[:2], "pole": observation[2:]}


def dict_balance(observations, envs):
    """The balance rule reading the Dict observation (batched: a dict of arrays)."""
    pole = np.asarray(observations["pole"])
    return (pole[:, 0] + pole[:, 1] > 0).astype(np.int64)


def _make_dict_cartpole(**kwargs):
    return DictCartPole(gym.make("CartPole-v1", **kwargs))


if "dartil-test/DictCartPole-v0" not in gym.registry:
    gym.register("dartil-test/DictCartPole-v0", entry_point=_make_dict_cartpole)
dartil.register_supervisor("dict-balance", lambda make_env, **options: dict_balance)


def push_hard(observations, envs):
    """A continuous supervisor (Pendulum's torque) beyond the action space's +-2."""
    return np.full((len(envs), 1), 5.0)


def slow_worker_start(driver: int, marker: str) -> None:
    """A pool worker's initializer that is still starting when the test terminates it:
    it writes ``marker`` once its signal handler is in place."""
    import pathlib
    import time

    from dartil.interrupts import worker_signals

    worker_signals(driver)
    pathlib.Path(marker).write_text("started")
    time.sleep(30)
