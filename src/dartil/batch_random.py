"""Many envs' random generators drawn ahead in one numpy pass, value for value.

A lockstep batch of episodes steps many envs at once, but each env owns its generator
(``env.np_random``, seeded at its reset), so a batched step cannot simply draw one array
from one generator: the histories would change. :class:`CoinPlan` keeps them. For envs
whose step draws ``u = np_random.random()`` and then, only when ``u < p``, one
``np_random.integers(k)`` (the Grid World's slip), it reads each generator's PCG64 stream
ahead as raw 64-bit words and works out, for every row and step, the coin and the 32-bit
value that ``integers(k)`` will map, so each step is a few array operations. At
:meth:`CoinPlan.leave` every generator is put where its own calls would have left it, so
the envs carry on as if stepped one by one.

It follows numpy's ``Generator`` (checked by the tests against the installed numpy):

* ``random()`` takes one word ``u`` and returns ``(u >> 11) * 2**-53``;
* ``integers(k)`` for ``1 < k < 2**32`` takes one 32-bit half (PCG64 hands out the low
  half of a fresh word and keeps the high half for the next 32-bit draw) and maps it by
  Lemire's method: ``(half * k) >> 32``, unless ``(half * k) mod 2**32`` falls below
  ``(2**32 - k) mod k``, when numpy draws again. That happens with probability below
  ``k / 2**32``; :meth:`CoinPlan.rejects` says whether it would, so the caller can step
  those envs one at a time instead.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

__all__ = ["CoinPlan", "supports"]

_LOW32 = np.uint64(0xFFFFFFFF)
_TO_DOUBLE = 1.0 / 9007199254740992.0  # 2**-53


def supports(generators: Sequence[np.random.Generator]) -> bool:
    """Whether :class:`CoinPlan` reproduces these generators (PCG64 ones)."""
    return all(type(g.bit_generator) is np.random.PCG64 for g in generators)


class CoinPlan:
    """``steps`` repetitions of "a coin ``random() < probability``; on heads, ``integers(k)``"
    for each of ``generators`` (one row each), worked out ahead.

    Attributes:
        heads: ``(rows, steps)`` bool, each step's coin.
        halves: ``(rows, steps)`` uint64, the 32-bit value each heads step's
            ``integers(k)`` maps (see :meth:`codes`); 0 on tails.
    """

    def __init__(
        self, generators: Sequence[np.random.Generator], steps: int, probability: float
    ) -> None:
        if not supports(generators):
            raise TypeError("CoinPlan reproduces PCG64 generators only")
        self.generators = list(generators)
        self._start = [g.bit_generator.state for g in self.generators]
        n = len(self.generators)
        # Each step takes one word, and at most one more for a 32-bit half.
        words = np.empty((n, 2 * steps + 1), dtype=np.uint64)
        try:
            for row, generator in enumerate(self.generators):
                # Read ahead on the generator itself: leave() winds it back to the words used.
                words[row] = generator.bit_generator.random_raw(words.shape[1])
        except BaseException:  # (an interrupt, say) the generators are left as they were
            for generator, state in zip(self.generators, self._start, strict=True):
                generator.bit_generator.state = state
            raise
        # Where each generator stands once read: anything else that draws from it before
        # leave() shows as a change.
        self._read = [g.bit_generator.state for g in self.generators]
        # Which word would come up heads as a coin, all at once; then where each row's
        # coins and halves fall, for all rows together.
        is_heads = (words >> np.uint64(11)).astype(np.float64) * _TO_DOUBLE < probability
        holding = np.array([state["has_uint32"] == 1 for state in self._start])
        half = np.array([state["uinteger"] for state in self._start], dtype=np.uint64)
        walk = _walk(is_heads, words, steps, holding, half)
        self.heads, self.halves = walk.heads, walk.halves
        # Per row and step: words taken, whether PCG64 then keeps a half, and that half.
        self._used, self._has_half, self._half = walk.used, walk.kept, walk.kept_half
        # The same, step-major: one step's coins for every row lie together.
        self.heads_by_step = np.ascontiguousarray(self.heads.T)

    def codes(self, levels: int) -> np.ndarray:
        """Each row's and step's coin and half as one number: ``levels`` on tails, and on
        heads ``floor(half * levels / 2**32)``, in ``[0, levels)``.

        For every k that divides ``levels``, a heads step's ``integers(k)`` is then
        ``code // (levels // k)``: with ``x = half * levels / 2**32``, ``floor(x / m) ==
        floor(floor(x) / m)`` for a whole ``m``. So a table indexed by code gives a step's
        outcome, coin and choice at once. ``(rows, steps)`` int64.
        """
        if not 1 <= levels <= 0xFFFFFFFF:
            raise ValueError(f"levels must be in [1, 2**32), got {levels}")
        scaled = (self.halves * np.uint64(levels)) >> np.uint64(32)
        return np.where(self.heads, scaled.astype(np.int64), levels)

    def rejects(self, ks: Sequence[int]) -> bool:
        """Whether numpy would draw again for some heads step, for some k in ``ks``."""
        for k in ks:
            if not 1 < k <= 0xFFFFFFFF:
                return True  # integers(1) draws nothing: not this plan
            k = np.uint64(k)
            leftover = (self.halves[self.heads] * k) & _LOW32
            if np.any(leftover < (np.uint64(2**32) - k) % k):
                return True
        return False

    def leave(self, steps_taken: Sequence[int]) -> None:
        """Put each generator where its own calls over ``steps_taken[row]`` steps would.

        Warns if something else drew from a generator meanwhile: those draws were not
        the ones it would have had, and are overwritten.
        """
        drawn = [
            g.bit_generator.state != read
            for g, read in zip(self.generators, self._read, strict=True)
        ]
        if any(drawn):
            warnings.warn(
                f"{sum(drawn)} env generator(s) were drawn from while their episodes were "
                "stepped as a batch; those draws differ from stepping each env alone",
                RuntimeWarning,
                stacklevel=2,
            )
        for row, (generator, taken) in enumerate(zip(self.generators, steps_taken, strict=True)):
            bit_generator = generator.bit_generator
            bit_generator.state = self._start[row]
            bit_generator.advance(int(self._used[row, taken]))
            state = bit_generator.state
            state["has_uint32"] = int(self._has_half[row, taken])
            state["uinteger"] = int(self._half[row, taken])
            bit_generator.state = state


class _Walk(NamedTuple):
    heads: np.ndarray  # (rows, steps) bool: each step's coin
    halves: np.ndarray  # (rows, steps) uint64: the half a heads step maps; 0 on tails
    used: np.ndarray  # (rows, steps + 1) int64: words taken before each step (and after all)
    kept: np.ndarray  # (rows, steps + 1) bool: whether PCG64 then keeps a half
    kept_half: np.ndarray  # (rows, steps + 1) uint64: the half it keeps (or kept last)


def _walk(
    is_heads: np.ndarray, words: np.ndarray, steps: int, holding: np.ndarray, half: np.ndarray
) -> _Walk:
    """Where every row's coins and halves fall, all rows and steps in a few array passes.

    A row's walk is a chain over (word position p, holding a half h): a step reads its
    coin from word p; on tails it goes to (p + 1, h), on heads with a half kept to
    (p + 1, False), and on heads without one it splits word p + 1 (low half used, high
    half kept) and goes to (p + 2, True). Rather than follow each chain step by step,
    pointer doubling composes the one-step map with itself, so the positions at steps
    ``0 .. steps`` come out in ``log2(steps)`` gathers. The half used on a heads step
    with h set is the high half of the latest split before it (or the generator's own
    kept half, if there was none).
    """
    n, width = words.shape
    nodes = 2 * width  # node = 2 p + h, per row; a row's nodes follow the previous row's
    p = np.arange(width)
    coin = is_heads.astype(np.int64)
    split_next = np.minimum(p + 2, width - 1)[None, :]
    plus_one = np.minimum(p + 1, width - 1)[None, :]
    # The one-step map from (p, 0) and from (p, 1), as global node indices.
    from_free = np.where(is_heads, 2 * split_next + 1, 2 * plus_one)
    from_held = 2 * plus_one + (1 - coin)
    base = (np.arange(n) * nodes)[:, None]
    jump = (np.stack([from_free, from_held], axis=2).reshape(n, nodes) + base).ravel()
    sequence = (base + holding.astype(np.int64)[:, None]).reshape(n, 1)
    while sequence.shape[1] < steps + 1:
        ahead = jump[sequence[:, : steps + 1 - sequence.shape[1]]]
        sequence = np.concatenate([sequence, ahead], axis=1)
        jump = jump[jump]
    local = sequence - base
    position, held = local >> 1, (local & 1).astype(bool)
    rows = np.arange(n)[:, None]
    before, before_held = position[:, :steps], held[:, :steps]
    heads = is_heads[rows, before]
    splits = heads & ~before_held
    split_word = words[rows, np.minimum(before + 1, width - 1)]
    # The latest split up to each step (inclusive), -1 for none: its high half is kept.
    latest = np.maximum.accumulate(np.where(splits, np.arange(steps), -1), axis=1)
    high = split_word >> np.uint64(32)
    after = np.where(latest >= 0, high[rows, np.maximum(latest, 0)], half[:, None])
    kept_half = np.concatenate([half[:, None], after], axis=1)
    halves = np.where(splits, split_word & _LOW32, np.where(heads, kept_half[:, :steps], 0))
    return _Walk(
        heads=heads,
        halves=halves.astype(np.uint64),
        used=position.astype(np.int64),
        kept=held,
        kept_half=kept_half.astype(np.uint64),
    )
