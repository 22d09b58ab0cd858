"""Sets of 1-D integer keys (packed block coordinates), for the level-set operations.

``np.unique`` and ``np.isin`` import :mod:`numpy.ma` on their first call (numpy 2
checks its argument for a masked array), about a tenth of numpy's own import time: a
cost a small ``distmap fog`` or ``distmap segment`` paid for nothing. These give the
same results on plain integer arrays with one sort (or one binary search).
"""

from __future__ import annotations

import numpy as np

__all__ = ["unique", "unique_first", "member"]


def unique(a) -> np.ndarray:
    """``np.unique(a)`` of a 1-D integer array: its distinct values, sorted."""
    s = np.sort(np.asarray(a).reshape(-1))
    if s.size < 2:
        return s
    keep = np.empty(s.size, bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def unique_first(a) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(a, return_index=True)`` of a 1-D integer array: its distinct values,
    sorted, and the index of the first occurrence of each (int64)."""
    a = np.asarray(a).reshape(-1)
    order = np.argsort(a, kind="stable")  # equal values keep their order: the first comes first
    s = a[order]
    keep = np.ones(s.size, bool)
    if s.size > 1:
        np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep], order[keep].astype(np.int64, copy=False)


def member(sorted_keys: np.ndarray, q) -> np.ndarray:
    """``np.isin(q, sorted_keys)`` where ``sorted_keys`` is sorted and unique: a bool
    array of ``q``'s shape."""
    q = np.asarray(q)
    if not sorted_keys.size:
        return np.zeros(q.shape, bool)
    i = np.minimum(np.searchsorted(sorted_keys, q), sorted_keys.size - 1)
    return sorted_keys[i] == q
