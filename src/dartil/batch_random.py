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
            ``integers(k)`` maps (see :meth:`choices`); 0 on tails.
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
        # Which word would come up heads as a coin, all at once; the loop only follows
        # where each row's coins and halves fall.
        is_heads = (words >> np.uint64(11)).astype(np.float64) * _TO_DOUBLE < probability
        walks = [
            _follow(coins, row_words, steps, state["has_uint32"] == 1, state["uinteger"])
            for state, coins, row_words in zip(
                self._start, is_heads.tolist(), words.tolist(), strict=True
            )
        ]
        # Each row's walk as arrays, converted once for all rows (not row by row).
        heads, halves, used, kept, kept_half = (list(field) for field in zip(*walks, strict=True))
        self.heads = np.array(heads, dtype=bool).reshape(n, steps)
        self.halves = np.array(halves, dtype=np.uint64).reshape(n, steps)
        # Per row and step: words taken, whether PCG64 then keeps a half, and that half.
        self._used = np.array(used, dtype=np.int64).reshape(n, steps + 1)
        self._has_half = np.array(kept, dtype=bool).reshape(n, steps + 1)
        self._half = np.array(kept_half, dtype=np.uint64).reshape(n, steps + 1)
        # The same, step-major: one step's values for every row lie together.
        self.heads_by_step = np.ascontiguousarray(self.heads.T)
        self.halves_by_step = np.ascontiguousarray(self.halves.T)

    @staticmethod
    def choices(halves: np.ndarray, k: np.ndarray | int) -> np.ndarray:
        """``integers(k)`` from each 32-bit half (valid where :meth:`rejects` is False)."""
        return ((halves * np.asarray(k, dtype=np.uint64)) >> np.uint64(32)).astype(np.int64)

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


def _follow(coins: list, words: list, steps: int, holding: bool, half: int) -> tuple:
    """Where one row's coins and halves fall, as lists (plain Python: a short sequential
    walk): per step its coin and half, and after each step the words taken, whether a
    half is kept and which."""
    heads, halves = [False] * steps, [0] * steps
    used, kept, kept_half = [0] * (steps + 1), [holding] * (steps + 1), [half] * (steps + 1)
    position = 0
    for t in range(steps):
        if coins[position]:
            heads[t] = True
            if holding:
                halves[t], holding = half, False
            else:
                word = words[position + 1]
                halves[t], half, holding = word & 0xFFFFFFFF, word >> 32, True
                position += 1
        position += 1
        used[t + 1], kept[t + 1], kept_half[t + 1] = position, holding, half
    return heads, halves, used, kept, kept_half
