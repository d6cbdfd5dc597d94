"""Policies: one home for a policy's code and its files.

- :mod:`~dartil.policy.trained`: :class:`Policy`, a policy trained by dartil, loaded
  anywhere (:func:`load_policy`; :func:`save_policy` writes what ``Run.save`` does);
- :mod:`~dartil.policy.file`: a policy directory's files (the card and the learner, each
  checksummed);
- :mod:`~dartil.policy.expert`: :class:`ExpertPolicy`, the shipped MuJoCo experts'
  network in numpy, with its card (what ``dartil.experts`` loads and trains).
"""

from dartil.policy.expert import ExpertCardError, ExpertPolicy, read_card
from dartil.policy.file import PolicyFileError
from dartil.policy.trained import Policy, load_policy, save_policy

__all__ = [
    "ExpertCardError",
    "ExpertPolicy",
    "Policy",
    "PolicyFileError",
    "load_policy",
    "read_card",
    "save_policy",
]
