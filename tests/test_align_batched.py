"""The lag estimators correlate all of a skeleton's points in one pass (one spline per validity mask,
FFTs in blocks of rows): each point's estimate must be exactly the one it gets alone, whatever the
block size, and a point without structure must fail alone without taking the others down."""
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from fusekin.align import clock, estimate_lag, estimate_lag_points
from fusekin.errors import AlignmentError


def _signals(p=6, seed=3):
    rng = np.random.default_rng(seed)
    tb = np.arange(0, 40, 0.01)
    ta = np.sort(rng.uniform(10, 35, 700))                      # jittered device stamps
    knots = np.arange(-20, 80, 0.4)
    lags = rng.uniform(-1.5, 1.5, p)
    A, B = [], []
    for i in range(p):
        f = CubicSpline(knots, rng.normal(0, 0.1, knots.size))
        A.append(f(ta + lags[i]) + rng.normal(0, 0.003, ta.size))
        B.append(f(tb))
    A, B = np.array(A), np.array(B)
    A[1, 100:160] = np.nan                                       # a gap in one row only: its own spline
    A[2] = np.nan                                                # never seen
    return ta, A, tb, B, lags


@pytest.mark.parametrize("block_bytes", [1, 10**5, 2**24])
def test_every_row_of_the_batch_is_the_row_alone(monkeypatch, block_bytes):
    ta, A, tb, B, lags = _signals()
    monkeypatch.setattr(clock, "_BLOCK_BYTES", block_bytes)    # 1: one row per FFT block
    batch = clock._estimate_lags(ta, A, tb, B, 3.0, None, 0.0, True, None)
    for i, e in enumerate(batch):
        if i == 2:
            assert isinstance(e, AlignmentError)
            with pytest.raises(AlignmentError, match="constant"):
                estimate_lag(ta, A[i], tb, B[i], max_lag_s=3.0, center_s=0.0)
            continue
        alone = estimate_lag(ta, A[i], tb, B[i], max_lag_s=3.0, center_s=0.0)
        assert repr(e) == repr(alone)                           # every field, to the last bit (NaN too)
        assert e.lag_s == pytest.approx(lags[i], abs=0.01)      # and right


def test_points_estimate_unchanged_by_block_size(monkeypatch):
    rng = np.random.default_rng(5)
    tb = np.arange(0, 30, 0.01)
    ta = np.arange(3, 27, 1 / 30)
    knots = np.arange(-10, 50, 0.5)
    f = CubicSpline(knots, rng.normal(0, 0.2, (knots.size, 8, 3)))
    b, a = f(tb), f(ta + 0.25) + rng.normal(0, 0.004, (ta.size, 8, 3))
    whole = estimate_lag_points(ta, a, tb, b, max_lag_s=2.0, center_s=0.0)
    monkeypatch.setattr(clock, "_BLOCK_BYTES", 1)
    assert repr(estimate_lag_points(ta, a, tb, b, max_lag_s=2.0, center_s=0.0)) == repr(whole)
    assert whole.lag_s == pytest.approx(0.25, abs=0.005) and whole.n_overlap == 8


def test_gap_bridge_of_many_columns_is_each_column_alone():
    from fusekin.preprocess import fill_linear

    rng = np.random.default_rng(11)
    X = rng.normal(size=(50, 9))
    X[rng.random(X.shape) < 0.3] = np.nan
    X[:, 4] = np.nan                                            # never seen: zeros
    X[:3, 0], X[-2:, 0] = np.nan, np.nan                        # ends: held
    out = fill_linear(X)
    for c in range(9):
        assert np.array_equal(out[:, c:c + 1], fill_linear(X[:, c:c + 1]))
    assert (out[:, 4] == 0).all() and out[0, 0] == out[3, 0] and out[-1, 0] == out[-3, 0]
    ok = np.flatnonzero(np.isfinite(X[:, 1]))
    assert np.allclose(out[:, 1], np.interp(np.arange(50), ok, X[ok, 1]), rtol=0, atol=1e-15)
