"""How dartil trains an expert: the algorithm and its settings.

For the shipped MuJoCo experts the settings are rl-baselines3-zoo's tuned ones for the
MuJoCo v4 tasks (``hyperparams/trpo.yml`` and ``hyperparams/ppo.yml``), used on
Gymnasium's v5 envs. TRPO (sb3-contrib) trains Hopper and Walker2d; HalfCheetah, where
TRPO is weak, uses PPO. Where rl-baselines3-zoo has tuned settings for an env and an
algorithm (:data:`ZOO`: its SAC for Pendulum and the MuJoCo tasks), those are used. Any
other Gymnasium env with a Box action space trains with an algorithm one names
(:data:`ALGORITHMS`) at stable-baselines3's (or sb3-contrib's) default settings, and its
card says so. Observations are normalised (VecNormalize), and
the statistics ship with the policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["ALGORITHMS", "RECIPES", "ZOO", "Recipe", "recipe"]

#: The algorithms an expert can be trained with: stable-baselines3's PPO, A2C, SAC and
#: TD3, sb3-contrib's TRPO.
ALGORITHMS = ("PPO", "TRPO", "A2C", "SAC", "TD3")
#: The steps of a recipe made of an algorithm's defaults (``--steps`` changes them).
DEFAULT_STEPS = 1_000_000
_ZOO = "rl-baselines3-zoo's tuned MuJoCo settings"

#: rl-baselines3-zoo's TRPO settings for MuJoCo (its ``mujoco-defaults``).
_TRPO_MUJOCO = {
    "batch_size": 128,
    "n_steps": 1024,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "sub_sampling_factor": 1,
    "cg_max_steps": 25,
    "cg_damping": 0.1,
    "n_critic_updates": 20,
    "learning_rate": 1e-3,
}

#: rl-baselines3-zoo's PPO settings for HalfCheetah.
_PPO_HALFCHEETAH = {
    "batch_size": 64,
    "n_steps": 512,
    "gamma": 0.98,
    "learning_rate": 2.0633e-05,
    "ent_coef": 0.000401762,
    "clip_range": 0.1,
    "n_epochs": 20,
    "gae_lambda": 0.92,
    "max_grad_norm": 0.8,
    "vf_coef": 0.58096,
}


@dataclass(frozen=True)
class Recipe:
    """One expert's training: the algorithm, its settings, its budget and its bar.

    Attributes:
        env_id: the Gymnasium id (v5 on the ``mujoco`` package).
        algorithm: ``"TRPO"`` (sb3-contrib) or ``"PPO"`` (stable-baselines3).
        steps: the environment steps to train for.
        n_envs: parallel copies of the env in one process (a DummyVecEnv).
        hyperparameters: the algorithm's keyword arguments.
        policy_kwargs: the policy's (its network; SB3's default is 2 x 64 tanh).
        target_return: the return at T = 1000 the issue asks the expert to reach (NaN:
            none set).
        settings_from: where the settings come from, as the card says it.
        horizons: the T of each return on the card; empty: the env's own time limit.
    """

    env_id: str
    algorithm: str
    steps: int
    target_return: float
    n_envs: int = 2
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    settings_from: str = _ZOO
    horizons: tuple[int, ...] = (1000, 500)


RECIPES: dict[str, Recipe] = {
    "Hopper-v5": Recipe("Hopper-v5", "TRPO", 1_000_000, 3000.0, 2, _TRPO_MUJOCO),
    # (1 M steps gave 3159 at T = 1000, under the bar: the shipped expert went on to 2 M)
    "Walker2d-v5": Recipe("Walker2d-v5", "TRPO", 2_000_000, 3500.0, 2, _TRPO_MUJOCO),
    # (planned for 1 M steps; a check at 400 k gave 5709 at T = 1000, above the bar, and
    # the shipped expert is that checkpoint: the budget is 400 k)
    "HalfCheetah-v5": Recipe(
        "HalfCheetah-v5",
        "PPO",
        400_000,
        3500.0,
        1,
        _PPO_HALFCHEETAH,
        {"log_std_init": -2.0, "ortho_init": False, "activation": "relu", "net_arch": 256},
    ),
}


def _zoo_sac(env_id: str, steps: int, source: str, **hyperparameters) -> Recipe:
    """rl-baselines3-zoo's tuned SAC for ``env_id`` (``hyperparams/sac.yml``, its entry
    ``source``), at the env's own horizon."""
    return Recipe(
        env_id,
        "SAC",
        steps,
        float("nan"),
        n_envs=1,
        hyperparameters=hyperparameters,
        settings_from=f"rl-baselines3-zoo's tuned settings for SAC on {source} "
        "(hyperparams/sac.yml)",
        horizons=(),
    )


#: rl-baselines3-zoo's tuned settings for other envs, by (env, algorithm): its SAC entries
#: for Pendulum and for the MuJoCo tasks (its v3 entries: 1 M steps, 10,000 random steps
#: first; 2 M for Humanoid; gamma 0.9999 for Swimmer), used on Gymnasium's v5 envs.
ZOO: dict[tuple[str, str], Recipe] = {
    ("Pendulum-v1", "SAC"): _zoo_sac("Pendulum-v1", 20_000, "Pendulum-v1", learning_rate=1e-3),
    **{
        (f"{task}-v5", "SAC"): _zoo_sac(
            f"{task}-v5",
            2_000_000 if task == "Humanoid" else 1_000_000,
            f"{task}-v3",
            learning_starts=10_000,
            **({"gamma": 0.9999} if task == "Swimmer" else {}),
        )
        for task in ("HalfCheetah", "Ant", "Hopper", "Walker2d", "Humanoid", "Swimmer")
    },
}


def recipe(env_id: str, algorithm: str | None = None) -> Recipe:
    """The recipe for ``env_id``: its shipped expert's (where dartil has one and
    ``algorithm`` is None or its own), rl-baselines3-zoo's tuned one for ``algorithm`` (or,
    with none given, for the env's one tuned algorithm) where :data:`ZOO` has it, else
    ``algorithm`` at its library's defaults; a ValueError naming what to give otherwise."""
    tuned = RECIPES.get(env_id)
    if algorithm is None:
        zoo = [r for (env, _), r in ZOO.items() if env == env_id]
        if tuned is None and len(zoo) == 1:
            return zoo[0]
        if tuned is None:
            raise ValueError(
                f"no tuned expert recipe for env {env_id!r} (dartil has {sorted(RECIPES)}, "
                f"and rl-baselines3-zoo's for {sorted({env for env, _ in ZOO})}): give an "
                f"algorithm ({', '.join(a.lower() for a in ALGORITHMS)}; on the command "
                "line --algorithm) to train at its library's default settings"
            )
        return tuned
    name = str(algorithm).upper()
    if name not in ALGORITHMS:
        raise ValueError(
            f"algorithm must be one of {', '.join(a.lower() for a in ALGORITHMS)}, got "
            f"{algorithm!r}"
        )
    if tuned is not None and tuned.algorithm == name:
        return tuned
    if (env_id, name) in ZOO:
        return ZOO[env_id, name]
    library = "sb3-contrib" if name == "TRPO" else "stable-baselines3"
    return Recipe(
        env_id,
        name,
        DEFAULT_STEPS,
        float("nan"),
        n_envs=1,
        settings_from=f"{library}'s default settings for {name} (no tuned ones for this env)",
        horizons=(),
    )
