"""nanmedian0 equals numpy's nanmedian (in float64) bit for bit."""

import numpy as np
import pytest

from ami3.core.robust import nanmedian0


@pytest.mark.parametrize("n", [1, 2, 3, 10, 11, 1000])
def test_nanmedian0_equals_numpy(n):
    rng = np.random.default_rng(n)
    cube = rng.normal(size=(n, 6, 7)).astype(np.float32)
    cube[:, 0, 0] = 1.5  # ties
    cube[:, 1, 1] = np.round(cube[:, 1, 1])
    if n > 1:
        cube[0, 2, 3] = np.nan  # some NaN
        cube[: n // 2 + 1, 4, 5] = np.nan  # most NaN
    cube[:, 5, 6] = np.nan  # all NaN
    with pytest.warns(RuntimeWarning, match="All-NaN"):
        expected = np.nanmedian(cube.astype(np.float64), axis=0)
    np.testing.assert_array_equal(nanmedian0(cube), expected)
