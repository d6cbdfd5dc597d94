"""MuJoCo experts that dartil trains here and ships: the supervisors of the published
version's experiments (Hopper, Walker2d, HalfCheetah).

``load_expert("Hopper-v5")`` gives the shipped :class:`ExpertPolicy` (numpy only: no torch
or stable-baselines3 needed to use it); ``load_expert(DIR)`` one of your own, written by
:func:`~dartil.experts.training.train_expert` (``dartil expert train ENV --out DIR``).
Each shipped expert has a ``card.json`` saying how it was trained and what it returns.
"""

from __future__ import annotations

from pathlib import Path

from dartil.experts.recipes import RECIPES, Recipe, recipe
from dartil.policy.expert import ExpertCardError, ExpertPolicy, read_card

__all__ = [
    "RECIPES",
    "SHIPPED",
    "ExpertCardError",
    "ExpertPolicy",
    "Recipe",
    "load_expert",
    "read_card",
    "recipe",
    "shipped_experts",
]

#: Where the shipped experts lie, one directory per env id.
SHIPPED = Path(__file__).parent / "shipped"


def shipped_experts() -> list[str]:
    """The env ids dartil ships an expert for."""
    return sorted(p.name for p in SHIPPED.iterdir() if (p / "card.json").is_file())


def load_expert(name_or_path: str | Path) -> ExpertPolicy:
    """The shipped expert of an env id (``"Hopper-v5"``), or the expert in a directory."""
    text = str(name_or_path)
    if (SHIPPED / text / "card.json").is_file():
        return ExpertPolicy.load(SHIPPED / text)
    path = Path(text)
    if path.is_dir():
        return ExpertPolicy.load(path)
    known = ", ".join(shipped_experts()) or "none yet"
    raise ExpertCardError(
        f"no expert {text!r}: neither a shipped one ({known}) nor a directory with a card.json"
    )
