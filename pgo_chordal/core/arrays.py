"""Array helpers shared by the core and the message adapters."""

from __future__ import annotations

import numpy as np

__all__ = ["differing_rows", "positions_in"]


def differing_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Ascending indices ``k`` where ``a[k]`` and ``b[k]`` differ in any element (same shapes, first axis rows).

    Where few rows differ, the flat comparison's non-zeros are few: finding them is ~4x faster than
    ``np.any(a != b, axis=...)``'s reduction over every row (0.4 against 1.5 ms for 50 000 rotations, 1 000
    of them changed); where many differ, that reduction is what runs.
    NaN differs from itself, as ``!=`` has it.
    """
    if a.shape != b.shape:
        raise ValueError(f"rows of shape {a.shape} compared with {b.shape}")
    rows = a.shape[0]
    if rows == 0:
        return np.zeros(0, dtype=np.int64)
    differ = np.not_equal(a, b).reshape(rows, -1)
    if np.count_nonzero(differ) > differ.size // 16:  # many: the reduction over rows is the cheaper way
        return np.flatnonzero(differ.any(axis=1))
    row = np.flatnonzero(differ.reshape(-1)) // differ.shape[1]  # ascending, repeated
    first = np.ones(row.size, dtype=bool)
    first[1:] = row[1:] != row[:-1]
    return row[first]


def positions_in(num: int, members: np.ndarray) -> np.ndarray:
    """``(num,)`` int64: each index's position in ``members`` (ascending indices in ``[0, num)``), -1 for the
    indices not in it -- a free vertex's block among the unknowns, say."""
    position = np.full(num, -1, dtype=np.int64)
    position[members] = np.arange(len(members))
    return position
