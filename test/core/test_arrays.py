"""pgo_chordal.core.arrays: ``differing_rows`` is the reduction ``np.any(a != b)`` over each row."""

from __future__ import annotations

import numpy as np
import pytest

from pgo_chordal.core.arrays import differing_rows


@pytest.mark.parametrize("shape", [(400, 3, 3), (400, 3), (400, 25), (1, 9), (400,)])
@pytest.mark.parametrize("fraction", [0.0, 0.002, 0.05, 0.5, 1.0])  # both sides of the switch to the reduction
def test_the_rows_where_any_element_differs(rng, shape, fraction):
    a = rng.normal(size=shape)
    b = a.copy()
    changed = rng.random(shape) < fraction
    b[changed] += 1.0
    b.reshape(shape[0], -1)[rng.random(shape[0]) < fraction, -1] = np.nan  # NaN differs, as != has it
    expected = np.flatnonzero(np.any((a != b).reshape(shape[0], -1), axis=1))
    np.testing.assert_array_equal(differing_rows(a, b), expected)


def test_empty_and_mismatched():
    assert differing_rows(np.zeros((0, 3)), np.zeros((0, 3))).size == 0
    with pytest.raises(ValueError, match="compared with"):
        differing_rows(np.zeros((3, 3)), np.zeros((4, 3)))
