"""Training a MuJoCo expert with stable-baselines3 / sb3-contrib, checkpointed and
resumable, then exporting it as an :class:`~dartil.policy.expert.ExpertPolicy`.

``train_expert("Hopper-v5", DIR)`` trains with the env's :class:`Recipe`, one thread,
saving the model and its VecNormalize statistics to ``DIR/training/`` every
``checkpoint_every`` steps; called again with the same ``DIR`` it goes on from the last
save (the optimiser, the normalisation statistics and the step count restored; the env's
random state is not, so a resumed run is not bit-identical to an unbroken one). At the end
it writes the expert (``policy.npz`` and ``card.json``) to ``DIR``.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from dartil.experts.recipes import Recipe, recipe
from dartil.files import atomic_write_text
from dartil.policy.expert import ExpertPolicy

__all__ = ["evaluate_policy", "export_policy", "train_expert"]

_TRAINING = "training"


def _needs(env_id: str = "Hopper-v5"):
    """stable-baselines3, sb3-contrib (and, for a MuJoCo env, the mujoco package), or an
    ImportError naming the extra."""
    try:
        if _is_mujoco(env_id):
            import mujoco  # noqa: F401
        import sb3_contrib
        import stable_baselines3
    except ImportError as error:
        raise ImportError(
            f"training an expert needs {error.name}: pip install 'dartil[mujoco]'"
        ) from None
    return stable_baselines3, sb3_contrib


def _is_mujoco(env_id: str) -> bool:
    import gymnasium as gym

    try:
        entry = gym.spec(env_id).entry_point
    except gym.error.Error:
        return False
    return "mujoco" in str(entry)


def _horizons(spec: Recipe) -> tuple[int, ...]:
    """The T of the card's returns: the recipe's, else the env's own time limit."""
    if spec.horizons:
        return spec.horizons
    import gymnasium as gym

    return (int(gym.spec(spec.env_id).max_episode_steps or 1000),)


def _algorithm(name: str, env_id: str):
    stable_baselines3, sb3_contrib = _needs(env_id)
    return sb3_contrib.TRPO if name == "TRPO" else getattr(stable_baselines3, name)


def _policy_kwargs(spec: Recipe) -> dict[str, Any]:
    import torch

    kwargs = dict(spec.policy_kwargs)
    if "activation" in kwargs:
        kwargs["activation_fn"] = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}[
            kwargs.pop("activation")
        ]
    if "net_arch" in kwargs:
        width = kwargs.pop("net_arch")
        kwargs["net_arch"] = {"pi": [width, width], "vf": [width, width]}
    return kwargs


def _vec_env(spec: Recipe, seed: int):
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize

    makers = [lambda: gym.make(spec.env_id) for _ in range(spec.n_envs)]
    venv = VecMonitor(DummyVecEnv(makers))
    venv.seed(seed)
    return VecNormalize(
        venv, norm_obs=True, norm_reward=True, gamma=spec.hyperparameters.get("gamma", 0.99)
    )


class _Saved:
    """The paths of a training run's checkpoint."""

    def __init__(self, directory: Path) -> None:
        self.root = directory / _TRAINING
        self.model = self.root / "model.zip"
        self.normalize = self.root / "vecnormalize.pkl"
        self.progress = self.root / "progress.json"

    def exists(self) -> bool:
        return self.model.is_file() and self.normalize.is_file() and self.progress.is_file()

    def save(self, model, elapsed: float, recipe_: Recipe, seed: int) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        for target, write in (
            (self.model, model.save),
            (self.normalize, model.get_vec_normalize_env().save),
        ):
            partial = target.with_name(f".{target.name}.{os.getpid()}.tmp")
            write(str(partial))
            written = partial if partial.exists() else Path(str(partial) + ".zip")
            os.replace(written, target)
        state = {
            "steps": int(model.num_timesteps),
            "seconds": elapsed,
            "env": recipe_.env_id,
            "seed": seed,
        }
        atomic_write_text(self.progress, json.dumps(state) + "\n")

    def read(self) -> dict:
        return json.loads(self.progress.read_text())


def _progress_callback(total: int, enabled: bool, every: int, checkpoint):
    from stable_baselines3.common.callbacks import BaseCallback

    class Progress(BaseCallback):
        """A rich bar with the mean return of the last 20 episodes; checkpoints."""

        def _on_training_start(self) -> None:
            self.returns: list[float] = []
            self.next_save = (self.num_timesteps // every + 1) * every
            self.bar = None
            if enabled:
                from rich.progress import Progress as Bar

                self.bar = Bar()
                self.bar.__enter__()
                self.task = self.bar.add_task("training", total=total, completed=self.num_timesteps)

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", ()):
                if "episode" in info:
                    self.returns = [*self.returns[-19:], float(info["episode"]["r"])]
            if self.bar is not None and self.n_calls % 200 == 0:
                text = f"return {np.mean(self.returns):.0f}" if self.returns else "return -"
                self.bar.update(self.task, completed=self.num_timesteps, description=text)
            if self.num_timesteps >= self.next_save:
                checkpoint(self.model)
                self.next_save += every
            return True

        def _on_training_end(self) -> None:
            if self.bar is not None:
                self.bar.update(self.task, completed=self.num_timesteps)
                self.bar.__exit__(None, None, None)

    return Progress()


def train_expert(
    env_id: str,
    directory: str | os.PathLike,
    *,
    algorithm: str | None = None,
    steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
    checkpoint_every: int = 50_000,
    evaluation_episodes: int = 20,
) -> ExpertPolicy:
    """Train (or go on training) the expert of ``env_id`` and write it to ``directory``.

    Args:
        env_id: a Gymnasium env with a Box action space: one of
            :data:`~dartil.experts.recipes.RECIPES` (RL Zoo's tuned settings), or any
            other with ``algorithm``.
        algorithm: ``"ppo"``, ``"trpo"``, ``"a2c"``, ``"sac"`` or ``"td3"`` at its
            library's default settings (None: the env's tuned recipe).
        directory: where the expert (``policy.npz``, ``card.json``) and the checkpoint
            (``training/``) go.
        steps: the environment steps (default: the recipe's).
        seed: the algorithm's and the envs' seed.
        progress: a progress bar with the mean return of the last 20 episodes.
        checkpoint_every: the steps between checkpoints.
        evaluation_episodes: the episodes of each return on the card (T = 1000 and 500
            for the MuJoCo recipes; the env's own time limit for the others).
    """
    import torch

    spec = recipe(env_id, algorithm)
    steps = spec.steps if steps is None else int(steps)
    directory = Path(directory)
    torch.set_num_threads(1)
    algorithm = _algorithm(spec.algorithm, env_id)
    saved = _Saved(directory)
    elapsed = 0.0
    if saved.exists():
        from stable_baselines3.common.vec_env import VecNormalize

        state = saved.read()
        venv = VecNormalize.load(str(saved.normalize), _vec_env(spec, seed).venv)
        model = algorithm.load(str(saved.model), env=venv, device="cpu")
        elapsed = float(state["seconds"])
    else:
        venv = _vec_env(spec, seed)
        model = algorithm(
            "MlpPolicy",
            venv,
            seed=seed,
            device="cpu",
            verbose=0,
            policy_kwargs=_policy_kwargs(spec),
            **spec.hyperparameters,
        )
    started = time.perf_counter()

    def checkpoint(m) -> None:
        saved.save(m, elapsed + time.perf_counter() - started, spec, seed)

    remaining = steps - int(model.num_timesteps)
    if remaining > 0:
        callback = _progress_callback(steps, progress, checkpoint_every, checkpoint)
        model.learn(total_timesteps=remaining, reset_num_timesteps=False, callback=callback)
        checkpoint(model)
    seconds = saved.read()["seconds"] if saved.exists() else elapsed
    policy = export_policy(model, venv)
    card = _card(spec, model, seed, seconds)
    for horizon in _horizons(spec):
        mean, std = evaluate_policy(policy, env_id, horizon, evaluation_episodes, seed=10_000)
        card[f"return_T{horizon}"] = {"mean": mean, "std": std, "episodes": evaluation_episodes}
    policy.save(directory, card)
    return ExpertPolicy.load(directory)


def _card(spec: Recipe, model, seed: int, seconds: float) -> dict[str, Any]:
    import gymnasium
    import stable_baselines3
    import torch

    from dartil._version import __version__

    versions = {
        "dartil": __version__,
        "stable_baselines3": stable_baselines3.__version__,
        "gymnasium": gymnasium.__version__,
        "torch": torch.__version__.split("+")[0],
        "python": platform.python_version(),
    }
    if _is_mujoco(spec.env_id):
        import mujoco

        versions["mujoco"] = mujoco.__version__
    if spec.algorithm == "TRPO":
        import sb3_contrib

        versions["sb3_contrib"] = sb3_contrib.__version__
    from dartil.machine import summary

    return {
        "env": spec.env_id,
        "algorithm": spec.algorithm,
        "hyperparameters": spec.hyperparameters,
        "policy_kwargs": spec.policy_kwargs,
        "n_envs": spec.n_envs,
        "steps": int(model.num_timesteps),
        "seed": seed,
        "training_seconds": round(seconds, 1),
        "machine": summary(),
        "versions": versions,
        "settings_from": _settings_from(spec),
    }


def _settings_from(spec: Recipe) -> str:
    """Where the card's settings come from, with rl-baselines3-zoo's file named once."""
    named = "zoo" not in spec.settings_from or "hyperparams/" in spec.settings_from
    return spec.settings_from + ("" if named else f" (hyperparams/{spec.algorithm.lower()}.yml)")


def export_policy(model, venv) -> ExpertPolicy:
    """The deterministic mean of an SB3 actor-critic ``model`` with the observation
    statistics of its VecNormalize ``venv``, as an :class:`ExpertPolicy` (with its
    training noise's ``log_std`` where the algorithm has a state-independent one)."""
    import torch

    policy = model.policy
    modules, squash = _actor_modules(policy)
    weights, biases, activation = [], [], None
    for module in modules:
        if isinstance(module, torch.nn.Linear):
            weights.append(module.weight.detach().double().numpy().copy())
            biases.append(module.bias.detach().double().numpy().copy())
        elif isinstance(module, torch.nn.Tanh | torch.nn.ReLU):
            activation = "tanh" if isinstance(module, torch.nn.Tanh) else "relu"
    space = model.action_space
    return ExpertPolicy(
        tuple(weights),
        tuple(biases),
        activation or "tanh",
        np.asarray(venv.obs_rms.mean, np.float64).copy(),
        np.asarray(venv.obs_rms.var, np.float64).copy(),
        float(venv.clip_obs),
        float(venv.epsilon),
        np.asarray(space.low, np.float64),
        np.asarray(space.high, np.float64),
        squash=squash,
        log_std=_log_std(policy),
    )


def _log_std(policy) -> np.ndarray | None:
    """An on-policy Gaussian policy's state-independent log standard deviations (its
    ``log_std`` parameter); None for SAC (state-dependent), TD3 (no noise) and gSDE."""
    log_std = getattr(policy, "log_std", None)
    if not hasattr(policy, "mlp_extractor") or getattr(policy, "use_sde", False):
        return None
    if log_std is None or tuple(log_std.shape) != tuple(policy.action_space.shape):
        return None
    return log_std.detach().double().numpy().copy()


def _actor_modules(policy) -> tuple[list, bool]:
    """The deterministic actor's layers, input first, and whether its output is squashed
    by a tanh into the bounds: an actor-critic's policy net and action head (PPO, TRPO,
    A2C), SAC's latent layers and mean head, TD3's actor (its last Tanh the squash)."""
    import torch

    if hasattr(policy, "mlp_extractor"):  # on-policy: Gaussian mean, clipped
        return [*policy.mlp_extractor.policy_net, policy.action_net], False
    actor = policy.actor
    if hasattr(actor, "latent_pi"):  # SAC: tanh(mu(latent))
        return [*actor.latent_pi, actor.mu], True
    layers = list(actor.mu)  # TD3: the Sequential ends in its Tanh
    if layers and isinstance(layers[-1], torch.nn.Tanh):
        layers = layers[:-1]
    return layers, True


def evaluate_policy(
    policy, env_id: str, horizon: int, episodes: int, seed: int = 0
) -> tuple[float, float]:
    """The mean and standard deviation of ``policy``'s return over ``episodes`` of at most
    ``horizon`` steps (episode e reset with seed ``seed + e``)."""
    import gymnasium as gym

    returns = []
    env = gym.make(env_id, max_episode_steps=horizon)
    try:
        policy.check_env(env)
        for e in range(episodes):
            observation, _ = env.reset(seed=seed + e)
            total, done = 0.0, False
            while not done:
                observation, reward, terminated, truncated, _ = env.step(
                    policy.predict(observation)
                )
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
    finally:
        env.close()
    return float(np.mean(returns)), float(np.std(returns))
