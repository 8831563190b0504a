"""Sorted-unique helpers for 1-D integer arrays, by one sort and a neighbour comparison.

``numpy.unique`` (numpy 2.x) goes through a hash table before it sorts: on the detector's
arrays (1e3-1e5 int64 keys: vote cells, support indices) it took 15-35x as long as a sort and a
comparison (measured: 110k keys 25.7 ms against 1.7 ms), and the detector asks hundreds of
times per scene. Same results, ascending.
"""

from __future__ import annotations

import numpy as np

__all__ = ["unique_ints", "unique_sorted"]


def unique_ints(values: np.ndarray) -> np.ndarray:
    """The distinct values of a 1-D integer array, ascending (``numpy.unique(values)``)."""
    return unique_sorted(np.sort(np.asarray(values).ravel()))


def unique_sorted(ordered: np.ndarray, *, return_index: bool = False, return_counts: bool = False):
    """The distinct values of an already ascending 1-D array, optionally with the index of
    each one's first occurrence and its count (``numpy.unique``'s ``return_index`` and
    ``return_counts``)."""
    ordered = np.asarray(ordered)
    first = np.ones(len(ordered), dtype=bool)
    if len(ordered) > 1:
        np.not_equal(ordered[1:], ordered[:-1], out=first[1:])
    values = ordered[first]
    if not (return_index or return_counts):
        return values
    out = [values]
    start = np.flatnonzero(first)
    if return_index:
        out.append(start)
    if return_counts:
        out.append(np.diff(np.r_[start, len(ordered)]))
    return tuple(out)
