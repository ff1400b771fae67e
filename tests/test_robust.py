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


@pytest.mark.parametrize("n", [1, 2, 3, 10, 11, 1000])
def test_nanmedian_sq0_equals_numpy_of_squares(n):
    """The variance median, ordered in float32, equals numpy's in float64 bit for bit."""
    from ami3.core.robust import nanmedian_sq0

    rng = np.random.default_rng(100 + n)
    cube = np.abs(rng.normal(size=(n, 6, 7))).astype(np.float32) * 3e-3
    cube[:, 0, 0] = 1.5e-3  # ties
    cube[0, 1, 1] = -1.0  # a negative value (left out)
    cube[-1, 1, 2] = 0.0  # a zero (left out)
    cube[0, 2, 2] = np.inf  # inf (left out)
    cube[:, 3, 3] = 3e38  # huge: the square overflows float32, not float64
    cube[:, 3, 4] = 1e-44  # subnormal float32
    if n > 1:
        cube[0, 2, 3] = np.nan
        cube[: n // 2 + 1, 4, 5] = np.nan
    cube[:, 5, 6] = np.nan  # all NaN
    x = cube.astype(np.float64)
    sq = np.where(np.isfinite(x) & (x > 0), x, np.nan) ** 2
    with pytest.warns(RuntimeWarning, match="All-NaN"):
        expected = np.nanmedian(sq, axis=0)
    np.testing.assert_array_equal(nanmedian_sq0(cube), expected)
    assert nanmedian_sq0(cube).tobytes() == expected.tobytes()
