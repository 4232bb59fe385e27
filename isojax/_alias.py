"""Walker alias tables built without a Python loop.

The sampler picks a proposal region with probability proportional to its weight
for every proposal, in O(1): one uniform slot index and one biased coin (Walker's
alias method). Tables of millions of regions are built here with prefix sums
and binary searches only, following the sweep construction of Hübschle-Schneider
and Sanders ("Parallel Weighted Random Sampling", 2019) in its prefix-sum form:

Scale the weights so that they average 1 over ``S`` slots (``q = S w / sum w``).
Light items (q < 1) keep their own slot and need ``d = 1 - q`` from heavy items;
heavy items are laid end to end on a line. Sweeping lights in order, light ``i``
is filled by the first heavy ``j`` whose cumulative surplus ``T_j = sum_{j'<=j}
(q_j' - 1)`` reaches the lights' cumulative deficit before ``i``; each heavy's
leftover ``r_j < 1`` becomes its own slot, topped up by heavy ``j + 1``. Every
slot then holds at most two items and the masses are exact.
"""

from __future__ import annotations

import numpy as np

__all__ = ["alias_table"]


def alias_table(weights: np.ndarray, log2_slots: int | None = None):
    """Alias table for sampling ``i`` with probability ``weights[i] / sum(weights)``.

    Parameters
    ----------
    weights : (R,) non-negative floats with a positive sum
    log2_slots : the table has ``2**log2_slots >= R`` slots (default: the smallest
        power of two >= R), so that a slot is the top bits of a random word.

    Returns
    -------
    prob : (S,) float32, the probability of keeping slot ``s``'s own item ``s``
    alias : (S,) int32, the item taken otherwise. Slots ``s >= R`` have ``prob = 0``.
    """
    w = np.asarray(weights, dtype=np.float64)
    n = w.shape[0]
    if n == 0 or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("alias_table needs finite, non-negative weights with a positive sum")
    if log2_slots is None:
        log2_slots = max(0, int(np.ceil(np.log2(n))))
    s = 1 << log2_slots
    if s < n:
        raise ValueError(f"2**{log2_slots} slots cannot hold {n} items")
    q = np.zeros(s)
    q[:n] = w * (s / w.sum())

    light = q < 1.0
    li = np.flatnonzero(light)
    hi = np.flatnonzero(~light)
    prob = np.ones(s)
    alias = np.arange(s, dtype=np.int64)

    d = 1.0 - q[li]
    p_end = np.cumsum(d)
    p_start = p_end - d  # lights' cumulative deficit before each light
    t = np.cumsum(q[hi] - 1.0)  # heavies' cumulative surplus
    nh = hi.shape[0]

    # light i is topped up by the first heavy whose cumulative surplus reaches p_start[i]
    j = np.minimum(np.searchsorted(t, p_start, side="left"), nh - 1)
    prob[li] = q[li]
    alias[li] = hi[j]

    # heavy j serves the lights with p_start <= T_j; what is left is its own slot,
    # topped up by the next heavy
    m = np.searchsorted(p_start, t, side="right")
    p_ext = np.concatenate([[0.0], p_end])
    r = np.clip(1.0 + t - p_ext[m], 0.0, 1.0)
    r[-1] = 1.0
    prob[hi] = r
    alias[hi[:-1]] = hi[1:]
    return prob.astype(np.float32), alias.astype(np.int32)


def alias_probabilities(prob: np.ndarray, alias: np.ndarray, n: int) -> np.ndarray:
    """The distribution an alias table encodes (for tests): (n,) probabilities."""
    s = prob.shape[0]
    out = np.bincount(np.arange(s), weights=prob.astype(np.float64), minlength=s)
    out += np.bincount(alias, weights=1.0 - prob.astype(np.float64), minlength=s)
    return out[:n] / s
