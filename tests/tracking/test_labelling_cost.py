"""Cost-only helpers of the labeller give exactly np.median's floats (speed4: same labels and confidences)."""

import numpy as np
import pytest

from tracking.labelling import _loo_medians, _median0


@pytest.mark.parametrize("n", range(2, 16))
def test_leave_one_out_medians_are_np_medians(n):
    rng = np.random.default_rng(n)
    for k in range(50):
        x = rng.normal(size=n) if k % 3 else rng.integers(0, 3, size=n).astype(float)  # ties too
        ref = np.array([np.median(np.delete(x, i)) for i in range(n)])
        assert np.array_equal(_loo_medians(x), ref)
    x = rng.normal(size=n)
    x[0] = np.nan  # np.median's NaN rule is kept
    ref = np.array([np.median(np.delete(x, i)) for i in range(n)])
    assert np.array_equal(_loo_medians(x), ref, equal_nan=True)


@pytest.mark.parametrize("n", range(1, 12))
def test_column_medians_are_np_medians(n):
    rng = np.random.default_rng(100 + n)
    for _ in range(50):
        a = rng.normal(size=(n, 3))
        assert np.array_equal(_median0(a), np.median(a, axis=0))
