import copy

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from fusekin import FormatError
from fusekin.align import (
    ClockModel,
    estimate_clock,
    estimate_lag,
    estimate_lag_points,
    robust_register,
)
from fusekin.errors import AlignmentError
from fusekin.geometry import kabsch
from fusekin.preprocess import butterworth_filtfilt


def body_motion(t0, t1, seed=0, fs=200.0, band_hz=1.0, sd_m=0.15):
    """A realistic joint height: band-limited random movement (0-1 Hz), 0.15 m SD, as a function of time."""
    rng = np.random.default_rng(seed)
    t = np.arange(t0, t1, 1 / fs)
    s = butterworth_filtfilt(rng.normal(size=t.size), fs, band_hz, 2)
    return CubicSpline(t, s / np.std(s) * sd_m)


# ------------------------------------------------------------------------------------------ lag

@pytest.mark.parametrize("lag", [-97.6544, -101.2371, -100.004])
def test_estimate_lag_recovers_known_lag_on_noisy_kinect_vs_markers(lag):
    rng = np.random.default_rng(1)
    f = body_motion(-20, 120)
    tb = np.arange(0, 60, 0.01)                                  # Qualisys, 100 Hz, 0.5 mm noise
    b = 1.2 + f(tb) + rng.normal(0, 0.0005, tb.size)
    ta = np.arange(100, 155, 1 / 30)                             # Kinect clock, 30 Hz, 5 mm noise
    a = 0.8 + f(ta + lag) + rng.normal(0, 0.005, ta.size)
    coarse = estimate_lag(ta, a, tb, b, refine=False)
    fine = estimate_lag(ta, a, tb, b)
    assert coarse.fs == pytest.approx(100.0)
    assert abs(coarse.lag_s - lag) <= 1.0 / coarse.fs            # within one grid sample
    assert abs(fine.lag_s - lag) <= 0.2 / fine.fs                 # a fraction of a sample
    assert fine.peak_corr > 0.95 and fine.confidence > 0.5 and not fine.at_edge


def test_estimate_lag_nan_tolerant():
    rng = np.random.default_rng(2)
    f = body_motion(-20, 120, seed=3)
    tb = np.arange(0, 60, 0.01)
    b = f(tb)
    b[1000:1300] = np.nan                                        # a 3 s marker gap
    ta = np.arange(0, 55, 1 / 30)
    a = f(ta + 2.5) + rng.normal(0, 0.005, ta.size)
    a[300:330] = np.nan
    e = estimate_lag(ta, a, tb, b)
    assert abs(e.lag_s - 2.5) < 0.2 / e.fs


def test_estimate_lag_points_weighted_median_resists_a_wrong_joint():
    # six joints with the true 0.3 s lag and one (a distorted, swapped joint) with a wrong 0.5 s lag
    tb = np.arange(0, 30, 0.01)
    ta = np.arange(0, 28, 1 / 30)
    b = np.full((tb.size, 8, 3), np.nan)
    a = np.full((ta.size, 8, 3), np.nan)
    for p in range(7):
        f = body_motion(-10, 50, seed=10 + p, sd_m=0.1)
        b[:, p] = 0.0
        a[:, p] = 0.0
        b[:, p, 2] = f(tb)
        a[:, p, 2] = f(ta + (0.5 if p == 0 else 0.3))
    a[:, 7] = 0.0                                # point 7: never seen by the reference -> not used
    e = estimate_lag_points(ta, a, tb, b)
    assert abs(e.lag_s - 0.3) < 0.01
    assert e.n_overlap == 7
    assert 0.6 < e.confidence <= 1.0              # six of seven agree
    with pytest.raises(AlignmentError, match="no point"):
        estimate_lag_points(ta, a[:, 7:], tb, b[:, 7:])


def test_lag_outside_search_range_is_flagged():
    f = body_motion(-20, 120, seed=4)
    tb = np.arange(0, 60, 0.01)
    ta = np.arange(0, 50, 1 / 30)
    near = estimate_lag(ta, f(ta + 3.3), tb, f(tb), max_lag_s=3.0)     # just outside: still rising
    assert near.at_edge and near.confidence == 0.0
    far = estimate_lag(ta, f(ta + 6.0), tb, f(tb), max_lag_s=3.0)      # far outside: no real peak
    assert far.confidence < 0.3 and far.peak_corr < 0.5


def test_periodic_signal_has_low_confidence():
    # repetitions of one movement: every period is an equally good alignment
    tb = np.arange(0, 60, 0.01)
    ta = np.arange(0, 50, 1 / 30)
    e = estimate_lag(ta, np.sin(2 * np.pi * 0.5 * (ta + 1.3)), tb, np.sin(2 * np.pi * 0.5 * tb), max_lag_s=5)
    assert e.peak_corr > 0.99
    assert e.confidence < 0.05


def test_constant_signal_cannot_be_aligned():
    t = np.arange(0, 10, 0.01)
    with pytest.raises(AlignmentError, match="constant"):
        estimate_lag(t, np.ones_like(t), t, np.sin(t))


# ---------------------------------------------------------------------------------------- clock

@pytest.mark.parametrize("ppm", [100.0, -80.0])
def test_estimate_clock_recovers_offset_and_rate(ppm):
    rng = np.random.default_rng(7)
    f = body_motion(-20, 340, seed=5)
    rate, offset = 1 + ppm * 1e-6, -97.6544
    t_ref_kinect = np.arange(2, 298, 1 / 30)                     # true capture instants
    t_dev = (t_ref_kinect - offset) / rate                      # what the Kinect's clock stamps
    a = 0.8 + f(t_ref_kinect) + rng.normal(0, 0.005, t_dev.size)
    tb = np.arange(0, 300, 0.01)
    b = 1.2 + f(tb) + rng.normal(0, 0.0005, tb.size)
    clock = estimate_clock(t_dev, a, tb, b)
    assert abs(clock.rate - rate) < 20e-6
    assert np.max(np.abs(clock.to_reference(t_dev) - t_ref_kinect)) < 2e-3
    assert clock.n_windows >= 20 and clock.residual_s < 2e-3
    np.testing.assert_allclose(clock.to_device(clock.to_reference(t_dev)), t_dev, atol=1e-9)


def test_short_record_falls_back_to_unit_rate():
    f = body_motion(-20, 60, seed=6)
    tb = np.arange(0, 15, 0.01)
    ta = np.arange(0, 14, 1 / 30)
    clock = estimate_clock(ta, f(ta + 0.75), tb, f(tb), window_s=20.0)
    assert isinstance(clock, ClockModel)
    assert clock.rate == 1.0 and abs(clock.offset_s - 0.75) < 2e-3


# ------------------------------------------------------------------------------------- Kabsch

@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), k=st.integers(3, 40))
def test_kabsch_recovers_known_pose_exactly(seed, k):
    rng = np.random.default_rng(seed)
    R0 = Rotation.random(random_state=seed).as_matrix()
    t0 = rng.uniform(-2, 2, 3)
    src = rng.normal(size=(k, 3)) * 0.3
    R, t = kabsch(src, src @ R0.T + t0)
    np.testing.assert_allclose(R, R0, atol=1e-9)
    np.testing.assert_allclose(t, t0, atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_kabsch_scale_weights_and_reference_implementation():
    rng = np.random.default_rng(3)
    R0 = Rotation.from_rotvec([0.3, -1.1, 0.4]).as_matrix()
    src = rng.normal(size=(12, 3))
    dst = 1.7 * src @ R0.T + [0.1, 0.2, 0.3]
    R, t, s = kabsch(src, dst, scale=True)
    assert s == pytest.approx(1.7) and np.allclose(R, R0, atol=1e-12)
    # zero weight (and NaN) points do not count
    bad = dst.copy()
    bad[:3] += 5.0
    bad[3] = np.nan
    R, t = kabsch(src, bad / 1.7, weights=np.r_[np.zeros(3), np.ones(9)])
    np.testing.assert_allclose(R, R0, atol=1e-12)
    np.testing.assert_allclose(t, np.array([0.1, 0.2, 0.3]) / 1.7, atol=1e-12)
    # agrees with scipy's weighted Wahba solution on centred, noisy data
    w = rng.uniform(0.2, 2.0, 12)
    noisy = src @ R0.T + rng.normal(0, 0.05, src.shape)
    R, _ = kabsch(src, noisy, weights=w)
    mu_s, mu_d = np.average(src, 0, w), np.average(noisy, 0, w)
    ref, _ = Rotation.align_vectors(noisy - mu_d, src - mu_s, weights=w)
    np.testing.assert_allclose(R, ref.as_matrix(), atol=1e-9)


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(10, 3))
    R, _ = kabsch(src, src * [1, 1, -1])                         # the best orthogonal fit is a mirror
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_kabsch_batched_matches_single_calls():
    rng = np.random.default_rng(6)
    src = rng.normal(size=(50, 5, 3))
    R0 = Rotation.random(50, random_state=1).as_matrix()
    dst = np.einsum("nij,nkj->nki", R0, src) + rng.normal(0, 0.01, src.shape)
    R, t = kabsch(src, dst)
    assert R.shape == (50, 3, 3) and t.shape == (50, 3)
    for i in (0, 17, 49):
        Ri, ti = kabsch(src[i], dst[i])
        np.testing.assert_allclose(R[i], Ri, atol=1e-12)
        np.testing.assert_allclose(t[i], ti, atol=1e-12)


def test_degenerate_geometry_raises_alignment_error():
    line = np.outer(np.arange(6.0), [1.0, 2.0, 3.0])
    with pytest.raises(AlignmentError, match="collinear"):
        kabsch(line, line + 1)
    with pytest.raises(AlignmentError, match="collinear"):
        robust_register(line, line + 1)
    two = np.array([[0.0, 0, 0], [1, 0, 0], [np.nan, 0, 0], [0, 1, 0]])
    with pytest.raises(AlignmentError, match="at least 3"):
        robust_register(two, two[[0, 1, 3, 2]])
    err = AlignmentError("x")
    assert isinstance(err, ValueError) and not isinstance(err, FormatError)


# ------------------------------------------------------------------------------ robust register

def rotation_error_deg(R, R0):
    return np.degrees(Rotation.from_matrix(R.T @ R0).magnitude())


@pytest.mark.parametrize("loss", ["huber", "tukey", "trim"])
@pytest.mark.parametrize("kind", ["random", "shifted"])
def test_robust_register_survives_20_percent_gross_outliers(loss, kind):
    rng = np.random.default_rng(21)
    R0 = Rotation.from_rotvec([0.4, -0.9, 1.6]).as_matrix()
    t0 = np.array([0.3, -1.2, 2.0])
    src = rng.normal(size=(40, 3)) * 0.3
    dst = src @ R0.T + t0 + rng.normal(0, 0.002, src.shape)      # 2 mm noise
    out = rng.choice(40, 8, replace=False)
    if kind == "random":
        dst[out] = rng.uniform(-1, 1, (8, 3)) + t0
    else:                                                        # one coherent gross error
        dst[out] += [0.5, 0.0, 0.2]
    lsq, _ = kabsch(src, dst)
    assert rotation_error_deg(lsq, R0) > 2.0                     # least squares is pulled away
    reg = robust_register(src, dst, loss=loss)
    inl = np.setdiff1d(np.arange(40), out)
    R_in, t_in = kabsch(src[inl], dst[inl])                       # the best one could do
    # Huber never gives a gross outlier zero weight: a small pull remains; the redescenders have none
    tol_deg, tol_m = (0.3, 2e-3) if loss == "huber" else (0.02, 2e-4)
    assert rotation_error_deg(reg.transform.R, R_in) < tol_deg
    assert np.max(np.abs(reg.transform.t - t_in)) < tol_m
    assert sorted(np.nonzero(~reg.inliers)[0]) == sorted(out)
    assert reg.sigma == pytest.approx(0.002, rel=0.3)
    np.testing.assert_allclose(reg.apply(src[inl]), dst[inl], atol=0.01)


def test_robust_register_nan_rows_and_scale():
    rng = np.random.default_rng(9)
    src = rng.normal(size=(20, 3))
    R0 = Rotation.from_rotvec([0.0, 0.5, 0.1]).as_matrix()
    dst = 0.001 * src @ R0.T                                     # mm -> m, say
    src[4] = np.nan
    dst[7, 1] = np.nan
    dst[[2, 11]] += 0.05
    reg = robust_register(src, dst, scale=True)
    assert reg.scale == pytest.approx(0.001, rel=1e-9)
    np.testing.assert_allclose(reg.transform.R, R0, atol=1e-9)
    assert np.isnan(reg.residuals[[4, 7]]).all()
    assert not reg.inliers[[2, 4, 7, 11]].any() and reg.inliers.sum() == 16



def test_the_alignment_holds_no_trial_recording_alive():
    """The marker equivalents the alignment keeps for select refer to the reference recording weakly:
    once the caller drops a trial's recordings they are freed (``fuse --trial all`` holds one trial at
    a time), and the kept equivalents are used only for the very recording they came from."""
    import gc
    import weakref
    from pathlib import Path

    from fusekin.io.session import read_session
    from fusekin.pipeline import read_and_align

    session = read_session(Path(__file__).resolve().parents[1] / "examples" / "session_S01")
    data = {}
    al = read_and_align(session, data)
    tid = next(t for t in data if t in al._equivalents)
    ref = data[tid][session.reference]
    kept = al.equivalents(tid, ref, session.markerset)
    assert kept is al._equivalents[tid][1]
    np.testing.assert_array_equal(al.equivalents(tid, copy.copy(ref), session.markerset), kept)
    gone = weakref.ref(ref)
    del ref, data
    gc.collect()
    assert gone() is None
