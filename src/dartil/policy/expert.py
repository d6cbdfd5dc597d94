"""An expert policy as dartil ships it: a small MLP in numpy, its observation
normalisation, and a card saying how it was made.

A trained expert is one directory:

- ``policy.npz``: the observation statistics (``obs_mean``, ``obs_var``, ``clip_obs``,
  ``epsilon``), the layers ``weight_i`` / ``bias_i`` of the deterministic mean (the
  policy network, then the action head), the action bounds and, for an on-policy
  algorithm's expert, ``log_std``, its training noise;
- ``card.json``: the env, the algorithm, its settings, steps, seed, versions, training
  time, the returns measured at T = 1000 and T = 500, and the SHA-256 of ``policy.npz``.

The policy acts as SB3's ``predict(obs, deterministic=True)`` does on a VecNormalize'd
env: ``a = clip(head(mlp(clip((x - mean) / sqrt(var + eps), -c, c))), low, high)``, so
using it needs neither torch nor stable-baselines3.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dartil.files import atomic_write_bytes, atomic_write_text

__all__ = ["ACTIVATIONS", "ExpertCardError", "ExpertPolicy", "read_card"]

#: The hidden layers' activations a policy may use.
ACTIVATIONS = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0)}
POLICY_FILE, CARD_FILE = "policy.npz", "card.json"
_FORMAT = 1


class ExpertCardError(ValueError):
    """An expert directory that cannot be used: missing, corrupt, or of another env."""


@dataclass(frozen=True)
class ExpertPolicy:
    """A deterministic MLP policy with observation normalisation, as a dartil supervisor.

    Attributes:
        weights, biases: the layers, input first; the last is the action head (linear).
        activation: the hidden layers' activation, ``"tanh"`` or ``"relu"``.
        obs_mean, obs_var, clip_obs, epsilon: VecNormalize's observation statistics.
        low, high: the action bounds the output is clipped to.
        card: what ``card.json`` says (empty for a policy not yet saved).
        clip_actions: clip the output to ``[low, high]`` (SB3's ``predict``); False gives
            the network's raw mean, the label of the authors' MuJoCo convention
            (:meth:`unclipped`, ``train(raw_actions=True)``).
        squash: the output goes through a tanh into ``[low, high]`` (SAC's and TD3's
            actors): ``low + (tanh(x) + 1) (high - low) / 2``, in the bounds already.
        log_std: the log standard deviations of the trained Gaussian policy's action
            noise, one per action dimension, state-independent (PPO, TRPO and A2C without
            gSDE): the noise the expert learned under (:meth:`training_covariance`).
            None where it was not kept: SAC's is state-dependent, TD3 has none, and of the
            shipped experts only Hopper-v5's has been exported again with it.
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activation: str
    obs_mean: np.ndarray
    obs_var: np.ndarray
    clip_obs: float
    epsilon: float
    low: np.ndarray
    high: np.ndarray
    card: dict[str, Any] | None = None
    clip_actions: bool = True
    squash: bool = False
    log_std: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}"
            )
        if self.log_std is not None and np.shape(self.log_std) != (self.action_size,):
            raise ValueError(
                f"log_std must have one entry per action dimension ({self.action_size}), got "
                f"shape {np.shape(self.log_std)}"
            )

    def training_covariance(self) -> np.ndarray:
        """Sigma of the Gaussian noise the expert was trained under, ``diag(exp(2
        log_std))``, on its raw mean action (SB3 samples ``N(mean, Sigma)`` and clips the
        sample to the bounds); an :class:`ExpertCardError` where it was not kept."""
        if self.log_std is None:
            env = (self.card or {}).get("env", "this expert")
            raise ExpertCardError(
                f"the expert of {env} keeps no training noise (log_std): only experts of an "
                "on-policy algorithm (ppo, trpo, a2c) exported since dartil kept it do; "
                "export it again from its training checkpoint (dartil expert train ENV "
                "--out DIR resumes and exports)"
            )
        return np.diag(np.exp(2.0 * np.asarray(self.log_std, np.float64)))

    @property
    def observation_size(self) -> int:
        return int(self.obs_mean.shape[0])

    @property
    def action_size(self) -> int:
        return int(self.low.shape[0])

    def predict(self, observations) -> np.ndarray:
        """The mean action at each observation (a batch ``(n, d)``, or one ``(d,)``),
        clipped to the bounds unless ``clip_actions`` is False."""
        x = np.asarray(observations, dtype=np.float64)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        if x.shape[1] != self.observation_size:
            raise ValueError(
                f"the expert takes observations of size {self.observation_size}, got shape "
                f"{np.shape(observations)}"
            )
        x = np.clip(
            (x - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon),
            -self.clip_obs,
            self.clip_obs,
        )
        act = ACTIVATIONS[self.activation]
        for weight, bias in zip(self.weights[:-1], self.biases[:-1], strict=True):
            x = act(x @ weight.T + bias)
        actions = x @ self.weights[-1].T + self.biases[-1]
        if self.squash:
            actions = self.low + (np.tanh(actions) + 1.0) * 0.5 * (self.high - self.low)
        elif self.clip_actions:
            actions = np.clip(actions, self.low, self.high)
        return actions[0] if single else actions

    def unclipped(self) -> ExpertPolicy:
        """This expert giving its raw mean action, not clipped to the bounds (the
        supervisor protocol's hook for ``train(raw_actions=True)``)."""
        return dataclasses.replace(self, clip_actions=False)

    def act(self, observations, envs: Sequence[Any] = ()) -> np.ndarray:
        """The supervisor protocol (:mod:`dartil.supervisors`): a batch of actions."""
        return self.predict(np.atleast_2d(observations)).astype(np.float32)

    def check_env(self, env) -> None:
        """Refuse an env whose spaces differ from the expert's, naming both."""
        shape = tuple(env.observation_space.shape or ())
        actions = tuple(env.action_space.shape or ())
        if shape != (self.observation_size,) or actions != (self.action_size,):
            trained = (self.card or {}).get("env", "another env")
            raise ExpertCardError(
                f"the expert was trained on {trained} (observations ({self.observation_size},), "
                f"actions ({self.action_size},)); this env has observations {shape} and "
                f"actions {actions}: give the expert of this env"
            )

    def __repr__(self) -> str:
        env = (self.card or {}).get("env", "?")
        return f"ExpertPolicy({env}, {self.activation}, {[w.shape[0] for w in self.weights]})"

    # -- the directory ----------------------------------------------------------------
    def save(self, directory: str | Path, card: dict[str, Any]) -> Path:
        """Write ``policy.npz`` and ``card.json`` (with the npz's checksum) atomically."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        arrays = {
            "format": np.array(_FORMAT),
            "activation": np.array(self.activation),
            "obs_mean": self.obs_mean,
            "obs_var": self.obs_var,
            "clip_obs": np.array(self.clip_obs),
            "epsilon": np.array(self.epsilon),
            "low": self.low,
            "high": self.high,
            **({"squash": np.array(True)} if self.squash else {}),
            **({"log_std": self.log_std} if self.log_std is not None else {}),
        }
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"weight_{i}"], arrays[f"bias_{i}"] = weight, bias
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        data = buffer.getvalue()
        atomic_write_bytes(directory / POLICY_FILE, data)
        card = {**card, "policy_sha256": hashlib.sha256(data).hexdigest(), "format": _FORMAT}
        atomic_write_text(directory / CARD_FILE, json.dumps(card, indent=2, sort_keys=True) + "\n")
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> ExpertPolicy:
        """The expert in ``directory``, its checksum checked (one-line errors otherwise)."""
        directory = Path(directory)
        card = read_card(directory)
        path = directory / POLICY_FILE
        try:
            data = path.read_bytes()
        except OSError as error:
            raise ExpertCardError(f"cannot read the expert's {path}: {error.strerror}") from None
        if hashlib.sha256(data).hexdigest() != card.get("policy_sha256"):
            raise ExpertCardError(
                f"{path} does not match the checksum in its {CARD_FILE}: the file is corrupt "
                "or was changed; train the expert again (dartil expert train)"
            )
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as arrays:
                return cls._of(dict(arrays), card)
        except (ValueError, KeyError, OSError) as error:
            raise ExpertCardError(f"{path} is not a dartil expert: {error}") from None

    @classmethod
    def _of(cls, arrays: dict[str, np.ndarray], card: dict) -> ExpertPolicy:
        layers = sum(1 for name in arrays if name.startswith("weight_"))
        if layers < 1:
            raise KeyError("no layers")
        return cls(
            tuple(np.asarray(arrays[f"weight_{i}"], np.float64) for i in range(layers)),
            tuple(np.asarray(arrays[f"bias_{i}"], np.float64) for i in range(layers)),
            str(arrays["activation"]),
            np.asarray(arrays["obs_mean"], np.float64),
            np.asarray(arrays["obs_var"], np.float64),
            float(arrays["clip_obs"]),
            float(arrays["epsilon"]),
            np.asarray(arrays["low"], np.float64),
            np.asarray(arrays["high"], np.float64),
            card,
            squash=bool(arrays.get("squash", False)),
            log_std=(np.asarray(arrays["log_std"], np.float64) if "log_std" in arrays else None),
        )


def read_card(directory: str | Path) -> dict[str, Any]:
    """The ``card.json`` of an expert directory, or an ExpertCardError saying why not."""
    path = Path(directory) / CARD_FILE
    try:
        card = json.loads(path.read_text())
    except FileNotFoundError:
        raise ExpertCardError(f"no expert at {directory}: {path} is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ExpertCardError(f"{path} is not a readable expert card: {error}") from None
    if not isinstance(card, dict) or "env" not in card:
        raise ExpertCardError(f"{path} is not an expert card (no 'env')")
    return card
