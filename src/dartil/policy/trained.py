"""A policy trained by dartil, loaded anywhere: ``dartil.load_policy(DIR)``.

:meth:`dartil.train.Run.save` writes the directory (:mod:`dartil.policy.file`: a card and
the learner, each checksummed); :func:`load_policy` reads it back as a :class:`Policy`,
whose ``act(observations)`` is the learner's actions, so it can be evaluated, handed on,
or used where a supervisor is expected.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dartil._version import __version__
from dartil.learners import as_features, batch_free_predict
from dartil.policy.file import PolicyFileError, read_policy, write_policy

__all__ = ["Policy", "PolicyFileError", "load_policy", "save_policy"]

#: A scikit-learn estimator's file, and a torch learner's.
JOBLIB, TORCH = "learner.joblib", "learner.pt"


class Policy:
    """A saved learner and its card.

    Attributes:
        learner: the fitted estimator.
        card: what the run that trained it recorded (``card.json``).
    """

    def __init__(self, learner: Any, card: dict[str, Any]) -> None:
        self.learner, self.card = learner, card

    def predict(self, observations) -> np.ndarray:
        """The learner's action at each observation (a batch)."""
        return np.asarray(batch_free_predict(self.learner, as_features(np.asarray(observations))))

    def act(self, observations, envs=()) -> np.ndarray:
        """The supervisor protocol (:mod:`dartil.supervisors`): a batch of actions."""
        actions = self.predict(observations)
        return actions.reshape(len(actions), -1) if actions.ndim == 1 and self._box else actions

    @property
    def _box(self) -> bool:
        return str(self.card.get("action_space", "")).startswith("Box")

    def check_env(self, env) -> None:
        """Refuse an env whose observation or action space differs from the one the
        policy was trained in, naming both."""
        for name in ("observation_space", "action_space"):
            trained, here = self.card.get(name), repr(getattr(env, name))
            if trained != here:
                raise PolicyFileError(
                    f"the policy was trained with {name} {trained}; this env's is {here}: "
                    "give the env it was trained on"
                )

    def __repr__(self) -> str:
        return f"Policy({self.card.get('method')}, {self.card.get('env')}, {self.learner!r})"


def save_policy(directory: str | Path, card: dict[str, Any], learner: Any) -> Path:
    """Write ``learner`` and ``card`` as a policy directory (:mod:`dartil.policy.file`)."""
    return write_policy(directory, {**card, "dartil": __version__}, _files(learner))


def _files(learner: Any) -> dict[str, bytes]:
    """The learner's file: a torch learner's state_dict, constructor parameters and fitted
    attributes (``learner.pt``), else joblib's dump of the estimator (``learner.joblib``)."""
    import io

    buffer = io.BytesIO()
    network = getattr(learner, "network_", None)
    if network is not None and hasattr(learner, "_network_args"):
        import torch

        fitted = {k: v for k, v in vars(learner).items() if k.endswith("_") and k not in _LIVE}
        kind = type(learner)
        torch.save(
            {
                "class": f"{kind.__module__}:{kind.__qualname__}",
                "params": learner.get_params(deep=False),
                "fitted": fitted,
                "state_dict": {k: v.detach().cpu() for k, v in network.state_dict().items()},
            },
            buffer,
        )
        return {TORCH: buffer.getvalue()}
    import joblib

    joblib.dump(learner, buffer)
    return {JOBLIB: buffer.getvalue()}


#: A torch learner's attributes that are rebuilt on load, not saved.
_LIVE = ("network_", "device_")


def _learner(files: dict[str, bytes], where: Path) -> Any:
    import io

    try:
        if TORCH in files:
            return _torch_learner(files[TORCH])
        import joblib

        return joblib.load(io.BytesIO(files[JOBLIB]))
    except KeyError:
        raise PolicyFileError(f"{where} holds neither {JOBLIB} nor {TORCH}") from None
    except PolicyFileError:
        raise
    except Exception as error:  # (checksummed: another library version, say)
        raise PolicyFileError(f"the learner in {where} does not load ({error})") from None


def _torch_learner(data: bytes) -> Any:
    """A torch learner built from its parameters, its fitted attributes and its weights."""
    import io

    import torch

    from dartil.plugins import import_object

    saved = torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)
    learner = import_object(saved["class"], "learner")(**saved["params"])
    vars(learner).update(saved["fitted"])
    learner.device_ = learner._device()
    network = learner._network(*learner._network_args())
    network.load_state_dict(saved["state_dict"])
    learner.network_ = network.to(learner.device_).eval()
    return learner


def load_policy(directory: str | Path, env: Any = None) -> Policy:
    """The policy saved in ``directory`` (by :meth:`dartil.train.Run.save` or
    ``dartil train --save-learner``), checked; with ``env``, checked against its spaces
    too. One-line :class:`dartil.policy.file.PolicyFileError` s name the file and what
    differs."""
    card, files = read_policy(directory, __version__)
    policy = Policy(_learner(files, Path(directory)), card)
    if env is not None:
        policy.check_env(env)
    return policy
