"""The batched UKF fast path against filterpy 2.0.0, and its building blocks against known values.

The reference (`filterpy_reference`) runs the same model joint by joint through filterpy's
`UnscentedKalmanFilter`, `MerweScaledSigmaPoints` and `rts_smoother`. Comparable part of the model:
constant-velocity motion, the camera-space measurement function, the depth/TrackingState noise, the
chi-square gate (filterpy's own Mahalanobis distance decides, independently), initialisation, and the
RTS smoother over every event. Not comparable, so switched off: the bone constraints (they couple joint
pairs, filterpy's filter is per joint) and the visibility model (it reads the fast path's estimate).
filterpy 2.0.0's `rts_smoother` ignores its `Qs` argument and uses `self.Q` for every step, so the
reference calls it one step at a time with that step's Q.

Synthetic data (also used by tests/test_fusion_engine.py and bench/bench_fusion.py): a 25-joint skeleton
standing, swaying and swinging its right arm; two sensors 2.5 m in front, 1.2 m to each side, at known
poses; Gaussian noise in camera space.
"""
from __future__ import annotations

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from filterpy.kalman import unscented_transform as fp_unscented_transform
from hypothesis import given, settings
from hypothesis import strategies as st

from fusekin.fusion import constraints as con
from fusekin.fusion import moments as mo
from fusekin.fusion import sigma_points as sp
from fusekin.fusion import smoother, ukf
from fusekin.fusion.engine import fuse_streams, merge_events
from fusekin.fusion.motion import cv_fx, process_noise, transition
from fusekin.fusion.noise import lab_measurements, measurement_variance
from fusekin.geometry import RigidTransform
from fusekin.models import kinect_model

# --------------------------------------------------------------------------------------------------
# synthetic data

#: Standing template, lab metres, z up, subject facing +x (y = subject's left).
TEMPLATE = np.array([
    [0, 0, 1.00], [0, 0, 1.25], [0, 0, 1.55], [0, 0, 1.70],
    [0, 0.18, 1.45], [0, 0.22, 1.17], [0, 0.24, 0.92], [0, 0.25, 0.85],
    [0, -0.18, 1.45], [0, -0.22, 1.17], [0, -0.24, 0.92], [0, -0.25, 0.85],
    [0, 0.09, 0.95], [0, 0.10, 0.52], [0, 0.10, 0.10], [0.1, 0.10, 0.03],
    [0, -0.09, 0.95], [0, -0.10, 0.52], [0, -0.10, 0.10], [0.1, -0.10, 0.03],
    [0, 0, 1.48], [0, 0.25, 0.78], [0.04, 0.25, 0.84], [0, -0.25, 0.78], [0.04, -0.25, 0.84]])

RIGHT_ARM = [9, 10, 11, 23, 24]


def skeleton(t, arm=True):
    """Joint positions (N, 25, 3) at times t: sway of the whole body, right arm swinging about the
    shoulder in the sagittal plane."""
    t = np.asarray(t, dtype=float)
    p = np.broadcast_to(TEMPLATE, (len(t), 25, 3)).copy()
    p[:, :, 0] += 0.2 * np.sin(0.5 * t)[:, None]
    p[:, :, 1] += 0.1 * np.sin(0.3 * t)[:, None]
    if arm:
        ang = 0.6 * np.sin(1.5 * t)[:, None]
        r = p[:, RIGHT_ARM] - p[:, 8:9]
        c, s = np.cos(ang), np.sin(ang)
        p[:, RIGHT_ARM, 0] = p[:, 8:9, 0] + c * r[..., 0] + s * r[..., 2]
        p[:, RIGHT_ARM, 2] = p[:, 8:9, 2] - s * r[..., 0] + c * r[..., 2]
    return p


def look_pose(eye, target=(0.0, 0.0, 1.0)):
    """Pose (R_cam, t_cam) of a Kinect at ``eye`` looking at ``target``: camera z toward the target,
    camera y up, x = y cross z (the sensor's left), so p_lab = R_cam p_cam + t_cam."""
    eye = np.asarray(eye, dtype=float)
    zc = np.asarray(target, dtype=float) - eye
    zc /= np.linalg.norm(zc)
    xc = np.cross([0.0, 0.0, 1.0], zc)
    xc /= np.linalg.norm(xc)
    return np.stack([xc, np.cross(zc, xc), zc], axis=1), eye


POSES = (look_pose([2.5, 1.2, 1.0]), look_pose([2.5, -1.2, 1.0]))


def bone_lengths():
    b = kinect_model().bones
    return np.linalg.norm(TEMPLATE[b[:, 1]] - TEMPLATE[b[:, 0]], axis=1)


def make_streams(duration=2.0, sd=0.01, seed=0, offsets=(0.0, 0.0137), poses=POSES, arm=True):
    """Two 30 Hz sensors observing the synthetic skeleton with iid Gaussian camera-space noise."""
    rng = np.random.default_rng(seed)
    out = []
    for i, ((R, tc), off) in enumerate(zip(poses, offsets)):
        t = np.arange(off, duration, 1 / 30)
        z = (skeleton(t, arm) - tc) @ R + rng.normal(scale=sd, size=(len(t), 25, 3))
        out.append((f"k{i}", t, z, np.full((len(t), 25), 2, np.int8), RigidTransform(R, tc)))
    return out


def no_constraints_no_visibility():
    p = ukf.load_params()
    from dataclasses import replace
    return ukf.FusionParams(replace(p.motion, constraints=False), replace(p.noise, occlusion=False))


# --------------------------------------------------------------------------------------------------
# the filterpy reference


def filterpy_reference(streams, t_out, params, smooth=True, joints=range(25)):
    """The fusion model (without constraints and visibility) joint by joint through filterpy 2.0.0.

    Returns positions (K, J, 3) and position covariances (K, J, 3, 3) at the output times after the
    first usable frame, and the index of the first such output.
    """
    mm, nm = params.motion, params.noise
    joints = list(joints)
    kind, src, idx = merge_events([s[1] for s in streams], t_out)
    events = [(streams[s][1][i], s, i) if k == 0 else (t_out[i], -1, i) for k, s, i in zip(kind, src, idx)]
    # initialisation: the first frame with a usable joint, for every joint (the fast path's rule)
    for n0, (t0, s0, i0) in enumerate(events):
        if s0 >= 0:
            var0, use0 = measurement_variance(streams[s0][2][i0], streams[s0][3][i0], None, nm)
            if use0.any():
                break
    R0, c0 = streams[s0][4].R, streams[s0][4].t
    z0 = streams[s0][2][i0]
    centroid = (np.where(use0[:, None], z0, 0) @ R0.T + c0)[use0].mean(axis=0)
    K = len(t_out)
    pos = np.zeros((K, len(joints), 3))
    cov = np.zeros((K, len(joints), 3, 3))
    first = None
    for jj, j in enumerate(joints):
        f = UnscentedKalmanFilter(6, 3, 1 / 30, hx=None, fx=cv_fx,
                                  points=MerweScaledSigmaPoints(6, mm.alpha, mm.beta, mm.kappa))
        x = np.zeros(6)
        P = np.zeros((6, 6))
        if use0[j]:
            x[:3] = R0 @ z0[j] + c0
            P[:3, :3] = R0 @ np.diag(var0[j]) @ R0.T
        else:
            x[:3] = centroid
            P[:3, :3] = mm.init_unknown_position_sd ** 2 * np.eye(3)
        P[3:, 3:] = mm.init_velocity_sd ** 2 * np.eye(3)
        f.x, f.P = x, P
        t_state = t0
        nodes_x, nodes_P, nodes_t, tick_node = [x.copy()], [P.copy()], [t0], {}
        for t, s, i in events[n0 + 1:]:
            dt = max(t - t_state, 0.0)
            f.Q = process_noise(dt, mm.q[j:j + 1])[0]
            f.predict(dt=dt)
            t_state = max(t, t_state)
            if s >= 0:
                R, c = streams[s][4].R, streams[s][4].t
                var, use = measurement_variance(streams[s][2][i][j:j + 1], streams[s][3][i][j:j + 1], None, nm)
                if use[0]:
                    xp, Pp = f.x.copy(), f.P.copy()
                    f.update(streams[s][2][i][j], R=np.diag(var[0]), hx=lambda v, R=R, c=c: R.T @ (v[:3] - c))
                    if f.mahalanobis ** 2 > nm.gate_d2:
                        f.x, f.P = xp, Pp
            else:
                tick_node[i] = len(nodes_x)
            nodes_x.append(f.x.copy())
            nodes_P.append(f.P.copy())
            nodes_t.append(t_state)
        xs, Ps = np.array(nodes_x), np.array(nodes_P)
        if smooth:
            for k in range(len(xs) - 2, -1, -1):
                dt = nodes_t[k + 1] - nodes_t[k]
                f.Q = process_noise(dt, mm.q[j:j + 1])[0]
                out, Pout, _ = f.rts_smoother(np.array([xs[k], xs[k + 1]]), np.array([Ps[k], Ps[k + 1]]),
                                              dts=[dt, 0.0])
                xs[k], Ps[k] = out[0], Pout[0]
        for k, n in tick_node.items():
            pos[k, jj] = xs[n, :3]
            cov[k, jj] = Ps[n, :3, :3]
        first = min(tick_node) if first is None else first
    return pos, cov, first


# --------------------------------------------------------------------------------------------------
# building blocks


def test_merwe_weights_match_filterpy():
    for n, (a, b, k) in [(6, (1.0, 2.0, 0.0)), (12, (1.0, 2.0, 0.0)), (6, (0.3, 2.0, -3.0))]:
        w = sp.merwe_weights(n, a, b, k)
        ref = MerweScaledSigmaPoints(n, a, b, k)
        np.testing.assert_allclose(w.Wm, ref.Wm, rtol=1e-14)
        np.testing.assert_allclose(w.Wc, ref.Wc, rtol=1e-14)
        assert w.Wm.sum() == pytest.approx(1.0)


def test_sigma_points_match_filterpy():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(4, 6, 6))
    P = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(6)
    x = rng.normal(size=(4, 6))
    w = sp.merwe_weights(6, 0.5, 2.0, 1.0)
    sig = x[:, None, :] + sp.sigma_offsets(sp.guarded_cholesky(P, 1e-12), w)
    ref = MerweScaledSigmaPoints(6, 0.5, 2.0, 1.0)
    for b in range(4):
        np.testing.assert_allclose(sig[b], ref.sigma_points(x[b], P[b]), atol=1e-12)
    # the transform of a linear map returns the mapped moments
    F = transition(0.1)
    mean, cov, _ = sp.unscented_transform(sig @ F.T, w)
    np.testing.assert_allclose(mean, x @ F.T, atol=1e-12)
    np.testing.assert_allclose(cov, F @ P @ F.T, atol=1e-10)


def test_process_noise_is_filterpys_continuous_white_noise():
    for dt, q in [(1 / 30, 2.0), (0.5, 0.1), (0.0, 1.0)]:
        ref = Q_continuous_white_noise(2, dt=dt, spectral_density=q, block_size=3, order_by_dim=False)
        np.testing.assert_allclose(process_noise(dt, np.array([q]))[0], ref, atol=1e-15)
    # exact discretisation: two steps compose into one
    F2 = transition(0.3)
    Q = lambda dt: process_noise(dt, np.array([1.5]))[0]
    np.testing.assert_allclose(F2 @ Q(0.2) @ F2.T + Q(0.3), Q(0.5), atol=1e-14)


def test_guarded_cholesky_repairs_indefinite_and_keeps_good_ones():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(3, 6, 6))
    P = A @ A.transpose(0, 2, 1) + np.eye(6)
    np.testing.assert_allclose(sp.guarded_cholesky(P, 1e-12), np.linalg.cholesky(P))
    bad = P.copy()
    bad[1] -= 50 * np.eye(6)                       # indefinite
    bad[2, 0, 0] = np.nan                          # cannot come out of the filter, but must not spread
    L = sp.guarded_cholesky(bad, 1e-9)
    assert np.isfinite(L).all()
    w = np.linalg.eigvalsh(L[1] @ L[1].T)
    assert w.min() >= 1e-9 * 0.99


def test_ukf_update_is_the_linear_kalman_update_for_an_affine_h():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(5, 6, 6)) * 0.1
    P = A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(6)
    x = rng.normal(size=(5, 6))
    R, c = POSES[0]
    z = rng.normal(size=(5, 3))
    Rn = np.broadcast_to(np.diag([1e-4, 2e-4, 4e-4]), (5, 3, 3))
    w = sp.merwe_weights(6, 1.0, 2.0, 0.0)
    up = sp.ukf_update(x, P, z, Rn, sp.camera_hx(R, c), w, 1e-12)
    H = np.hstack([R.T, np.zeros((3, 3))])
    S = H @ P @ H.T + Rn
    K = P @ H.T @ np.linalg.inv(S)
    y = z - ((x[:, :3] - c) @ R)
    np.testing.assert_allclose(up.x, x + (K @ y[..., None])[..., 0], atol=1e-10)
    np.testing.assert_allclose(up.P, P - K @ S @ K.transpose(0, 2, 1), atol=1e-12)
    np.testing.assert_allclose(up.d2, np.einsum("bi,bij,bj->b", y, np.linalg.inv(S), y), rtol=1e-9)
    # a gate below every distance rejects all: the prior comes back untouched
    up0 = sp.ukf_update(x, P, z, Rn, sp.camera_hx(R, c), w, 1e-12, gate_d2=-1.0)
    assert not up0.accepted.any()
    np.testing.assert_array_equal(up0.x, x)


def test_bone_update_equals_full_12_dim_unscented_transform():
    rng = np.random.default_rng(4)
    n = 3
    A = rng.normal(size=(n, 2, 6, 6)) * 0.03
    P = A @ np.swapaxes(A, -1, -2) + 1e-5 * np.eye(6)
    x = rng.normal(size=(n, 2, 6)) * 0.3
    length = np.array([0.3, 0.25, 0.4])
    var = 1e-4
    for alpha, beta, kappa in [(1.0, 2.0, 0.0), (0.5, 2.0, 1.0)]:     # the model's and a centre-weighted set
        w = sp.merwe_weights(12, alpha, beta, kappa)
        G = np.concatenate([P, x[..., None]], axis=-1)
        delta, res = con.bone_update(G, length, var, con.bone_terms(w))
        pts = MerweScaledSigmaPoints(12, alpha, beta, kappa)
        for b in range(n):
            xb = x[b].ravel()
            Pb = np.zeros((12, 12))
            Pb[:6, :6], Pb[6:, 6:] = P[b, 0], P[b, 1]
            sig = pts.sigma_points(xb, Pb)
            h = np.linalg.norm(sig[:, 6:9] - sig[:, :3], axis=1)[:, None]
            zp, S = fp_unscented_transform(h, pts.Wm, pts.Wc, np.array([[var]]))
            Pxz = ((sig - xb) * pts.Wc[:, None]).T @ (h - zp)
            K = Pxz / S
            full_dx = (K * (length[b] - zp)).ravel()
            full_dP = -K @ S @ K.T
            np.testing.assert_allclose(delta[b, :, :, 6].ravel(), full_dx, atol=1e-13)
            np.testing.assert_allclose(delta[b, 0, :, :6], full_dP[:6, :6], atol=1e-15)
            np.testing.assert_allclose(delta[b, 1, :, :6], full_dP[6:, 6:], atol=1e-15)
            assert res[b] == pytest.approx(length[b] - zp[0], abs=1e-14)


def _random_states(rng, J, scale=0.1, floor=1e-4):
    A = rng.normal(size=(J, 6, 6)) * scale
    return rng.normal(size=(J, 6)), A @ A.transpose(0, 2, 1) + floor * np.eye(6)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2 ** 16), dt=st.floats(0.0, 0.5))
def test_closed_form_predict_is_the_unscented_predict(seed, dt):
    rng = np.random.default_rng(seed)
    x, P = _random_states(rng, 5)
    q = rng.uniform(0.05, 3.0, size=5)
    w = sp.merwe_weights(6, 1.0, 2.0, 0.0)
    xu, Pu = sp.ukf_predict(x, P, transition(dt), process_noise(dt, q), w, 1e-12)
    PX = mo.predict_moments(mo.moments(x, P), dt, mo.make_predictor(q, lag=False))
    np.testing.assert_allclose(PX[:, :, 6], xu, atol=1e-10)
    np.testing.assert_allclose(PX[:, :, :6], Pu, atol=1e-10)
    # with the lag: the current block is the same, the lag's mean and covariance stay, C -> C F^T
    PXl = mo.predict_moments(mo.moments(x, P, lag=True), dt, mo.make_predictor(q, lag=True))
    np.testing.assert_allclose(PXl[:, 6:, 6:], PX, atol=1e-14)
    np.testing.assert_array_equal(PXl[:, :6, :6], mo.moments(x, P)[:, :, :6])
    np.testing.assert_array_equal(PXl[:, :6, 12], x)
    np.testing.assert_allclose(PXl[:, :6, 6:12], P @ transition(dt).T, atol=1e-14)
    np.testing.assert_allclose(PXl[:, 6:, :6], np.swapaxes(PXl[:, :6, 6:12], 1, 2), atol=1e-14)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2 ** 16), sensor=st.integers(0, 1))
def test_closed_form_update_is_the_unscented_update(seed, sensor):
    """The lab-space closed-form update (lab_measurements + update_moments) against the batched UT
    with the camera-space measurement function, on random states, measurements and noise."""
    rng = np.random.default_rng(seed)
    J = 6
    x, P = _random_states(rng, J)
    R, c = POSES[sensor]
    z_cam = (x[:, :3] - c) @ R + rng.normal(scale=0.05, size=(J, 3))
    state = rng.choice(np.array([0, 1, 2], np.int8), size=J, p=[0.2, 0.3, 0.5])
    nm = ukf.load_params().noise
    var, usable = measurement_variance(z_cam, state, None, nm)
    gate = 12.0
    w = sp.merwe_weights(6, 1.0, 2.0, 0.0)
    ref = sp.ukf_update(x, P, np.where(usable[:, None], z_cam, 0.0), var[:, :, None] * np.eye(3),
                         sp.camera_hx(R, c), w, 1e-12, usable, gate)
    z_lab, R_lab, use2, _ = lab_measurements(z_cam, state, R, c, nm)
    np.testing.assert_array_equal(use2, usable)
    z_pad = np.zeros((J, 3, 7))
    z_pad[:, :, 6] = z_lab
    PX, accepted, d2 = mo.update_moments(mo.moments(x, P), z_pad, R_lab, np.where(usable, gate, -1.0))
    np.testing.assert_array_equal(accepted, ref.accepted)
    np.testing.assert_allclose(PX[:, :, 6], ref.x, atol=1e-10)
    np.testing.assert_allclose(PX[:, :, :6], ref.P, atol=1e-10)
    np.testing.assert_allclose(d2[usable], ref.d2[usable], rtol=1e-9)


def test_lag_augmented_update_is_the_kalman_update_of_the_stacked_state():
    """update_moments on [[Pk, C, m], [C^T, P, x]] is the linear Kalman update of [x_k, x_now] with
    H = [0, I, 0]: the smoother's lag update."""
    rng = np.random.default_rng(8)
    J = 4
    A = rng.normal(size=(J, 12, 12)) * 0.1
    P12 = A @ A.transpose(0, 2, 1) + 1e-4 * np.eye(12)
    x12 = rng.normal(size=(J, 12))
    z = x12[:, 6:9] + rng.normal(scale=0.02, size=(J, 3))
    Rn = np.broadcast_to(np.diag([1e-4, 3e-4, 2e-4]), (J, 3, 3))
    z_pad = np.zeros((J, 3, 13))
    z_pad[:, :, 12] = z
    PX, acc, d2 = mo.update_moments(np.concatenate([P12, x12[:, :, None]], axis=2), z_pad, Rn, np.inf)
    H = np.zeros((3, 12))
    H[:, 6:9] = np.eye(3)
    S = H @ P12 @ H.T + Rn
    K = P12 @ H.T @ np.linalg.inv(S)
    y = z - x12[:, 6:9]
    assert acc.all()
    np.testing.assert_allclose(PX[:, :, 12], x12 + (K @ y[..., None])[..., 0], atol=1e-12)
    np.testing.assert_allclose(PX[:, :, :12], P12 - K @ S @ K.transpose(0, 2, 1), atol=1e-12)
    np.testing.assert_allclose(d2, np.einsum("bi,bij,bj->b", y, np.linalg.inv(S), y), rtol=1e-10)


def test_update_keeps_the_prior_of_joints_without_a_measurement_or_outside_the_gate():
    rng = np.random.default_rng(9)
    x, P = _random_states(rng, 4)
    PX0 = mo.moments(x, P)
    z_pad = np.zeros((4, 3, 7))
    z_pad[:, :, 6] = x[:, :3] + [[0.0, 0, 0.001], [0.5, 0, 0], [0.0, 0.001, 0], [0.0, 0, 0]]
    R = np.broadcast_to(1e-4 * np.eye(3), (4, 3, 3))
    gate = np.array([16.0, 16.0, -1.0, 16.0])           # joint 2 has no measurement
    PX, acc, _ = mo.update_moments(PX0, z_pad, R, gate)
    np.testing.assert_array_equal(acc, [True, False, False, True])   # joint 1: a 50 cm jump
    np.testing.assert_array_equal(PX[~acc], PX0[~acc])
    assert (np.trace(PX[acc][:, :3, :3], axis1=1, axis2=2) < np.trace(PX0[acc][:, :3, :3], axis1=1, axis2=2)).all()


def test_update_inverse_reads_the_lower_triangle_and_spd6_inverse_is_the_inverse():
    rng = np.random.default_rng(10)
    x, P = _random_states(rng, 40)
    A = rng.normal(size=(40, 3, 3)) * 0.05
    R = A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(3)
    z_pad = np.zeros((40, 3, 7))
    z_pad[:, :, 6] = x[:, :3] + rng.normal(size=(40, 3)) * 0.05
    PX, acc, d2 = mo.update_moments(mo.moments(x, P), z_pad, R, np.inf)
    # the textbook update with numpy's inverse
    S = P[:, :3, :3] + R
    y = z_pad[:, :, 6] - x[:, :3]
    K = P[:, :, :3] @ np.linalg.inv(S)
    np.testing.assert_allclose(d2, np.einsum("ji,ji->j", y, np.linalg.solve(S, y[..., None])[..., 0]), rtol=1e-10)
    np.testing.assert_allclose(PX[:, :, 6], x + (K @ y[..., None])[..., 0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(PX[:, :, :6], P - K @ np.swapaxes(P[:, :, :3], 1, 2), rtol=1e-9, atol=1e-12)
    assert acc.all()
    # an asymmetric upper triangle of S is ignored: the inverse is that of the symmetric lower one
    R2 = R.copy()
    R2[:, 0, 1] += 1.0
    R2[:, 1, 2] -= 2.0
    PX2, _, d2b = mo.update_moments(mo.moments(x, P), z_pad, R2, np.inf)
    np.testing.assert_array_equal(d2b, d2)
    np.testing.assert_array_equal(PX2, PX)
    B = rng.normal(size=(7, 5, 6, 6))
    P6 = B @ np.swapaxes(B, -1, -2) + 1e-3 * np.eye(6)
    P6[..., 3:, 3:] *= 100.0                             # position and velocity scales differ
    np.testing.assert_allclose(smoother.spd6_inverse(P6) @ P6, np.broadcast_to(np.eye(6), P6.shape), atol=1e-9)


def test_covariance_stays_symmetric_over_many_updates_without_a_tick():
    """Sixty seconds of frames and no output tick (nothing symmetrises in between): the rounding
    asymmetry must not grow (an innovation inverse read from both triangles amplifies it
    exponentially)."""
    streams = make_streams(duration=60.0, sd=0.01, seed=20)
    model = ukf.make_model([s[4] for s in streams], None, no_constraints_no_visibility())
    events = sorted((t, s, i) for s, st_ in enumerate(streams) for i, t in enumerate(st_[1]))
    state = None
    for t, s, i in events:
        state, _ = ukf.step(state, ukf.Measurement(t, s, streams[s][2][i], streams[s][3][i]), model)
    P = state.PX[:, :, :12]
    assert np.isfinite(P).all()
    assert np.abs(P - np.swapaxes(P, 1, 2)).max() < 1e-9 * np.abs(P).max()


def test_node_moments_restart_the_lag_symmetrically():
    rng = np.random.default_rng(11)
    x, P = _random_states(rng, 3)
    Pa = P.copy()
    Pa[:, 0, 4] += 1e-3                                  # upper-triangle noise is discarded
    PX = mo.node_moments(np.concatenate([Pa, x[:, :, None]], axis=2), lag=True)
    np.testing.assert_array_equal(PX, mo.moments(x, P, lag=True))
    np.testing.assert_array_equal(PX[:, :6, :6], P)
    np.testing.assert_array_equal(PX[:, 6:, 6:12], P)
    np.testing.assert_array_equal(PX[:, :6, 6:12], P)
    np.testing.assert_array_equal(PX[:, :, 12], np.concatenate([x, x], axis=1))
    lag = smoother.lag_of(PX)
    np.testing.assert_array_equal(lag.m, x)
    assert smoother.lag_of(mo.moments(x, P)) is None


def test_lab_measurements_are_the_camera_model_moved_and_blockwise_bit_exact():
    rng = np.random.default_rng(12)
    R, c = POSES[1]
    nm = ukf.load_params().noise
    z = rng.normal(size=(9, 25, 3)) + [0.0, 0.0, 2.5]
    s = rng.choice(np.array([0, 1, 2], np.int8), size=(9, 25))
    z[3, 4] = np.nan
    z_lab, cov, usable, tracked = lab_measurements(z, s, R, c, nm)
    var, use_ref = measurement_variance(z, s, None, nm)
    np.testing.assert_array_equal(usable, use_ref)
    np.testing.assert_allclose(z_lab[usable], z[usable] @ R.T + c, atol=1e-14)
    np.testing.assert_allclose(cov[usable], (R * var[usable][:, None, :]) @ R.T, rtol=1e-12, atol=1e-20)
    assert np.isfinite(z_lab).all() and np.isfinite(cov).all()
    np.testing.assert_array_equal(tracked, s == 2)
    for k in (0, 3, 8):                                  # one frame alone gives the block's bits
        one = lab_measurements(z[k], s[k], R, c, nm)
        for a, b in zip(one, (z_lab[k], cov[k], usable[k], tracked[k])):
            np.testing.assert_array_equal(a, b)


def test_bone_batches_are_joint_disjoint_and_cover_the_tree():
    bones = kinect_model().bones
    batches = con.bone_batches(bones)
    assert sorted(np.concatenate(batches).tolist()) == list(range(len(bones)))
    for b in batches:
        joints = bones[b].ravel()
        assert len(set(joints.tolist())) == len(joints)
    # SpineShoulder has four bones, so four batches are needed and greedy colouring finds four
    assert len(batches) == 4


def test_constraints_pull_a_stretched_bone_towards_its_length():
    streams = make_streams(duration=0.1, sd=0.0)
    model = ukf.make_model([s[4] for s in streams], bone_lengths(), ukf.load_params())
    st_, _ = ukf.step(None, ukf.Measurement(0.0, 0, streams[0][2][0], streams[0][3][0]), model)
    x = st_.x.copy()
    x[5, :3] += [0.0, 0.05, 0.0]                    # left elbow 5 cm out: two bones too long
    b = kinect_model().bones
    L = bone_lengths()
    err = lambda x: np.abs(np.linalg.norm(x[b[:, 1], :3] - x[b[:, 0], :3], axis=1) - L)
    x2, P2 = con.apply_constraints(x, st_.P, model)
    assert err(x2)[[5, 6]].max() < 0.5 * err(x)[[5, 6]].max()
    assert (np.linalg.eigvalsh(P2) > 0).all()


# --------------------------------------------------------------------------------------------------
# the fast path against filterpy


@pytest.mark.parametrize("smooth", [False, True])
def test_fast_path_agrees_with_filterpy(smooth):
    streams = make_streams(duration=1.5, sd=0.01, seed=5)
    # dropouts and tracking states that exercise the masks: NotTracked, Inferred, NaN, a missing frame
    st1 = streams[1][3].copy()
    st1[5:9, 6] = 0
    st1[10:14, 3] = 1
    z1 = streams[1][2].copy()
    z1[20, 7] = np.nan
    streams[1] = (streams[1][0], streams[1][1], z1, st1, streams[1][4])
    keep = np.ones(len(streams[0][1]), bool)
    keep[15:20] = False
    streams[0] = tuple(a[keep] if isinstance(a, np.ndarray) and a.shape[:1] == keep.shape else a
                       for a in streams[0])
    t_out = np.arange(0.01, 1.5, 1 / 30)
    params = no_constraints_no_visibility()
    fs = fuse_streams(streams, t_out, None, params, smooth=smooth)
    joints = [0, 3, 6, 7, 10]
    pos, cov, first = filterpy_reference(streams, t_out, params, smooth=smooth, joints=joints)
    assert first == fs.info["first_output"]
    np.testing.assert_allclose(fs.joints[first:, joints], pos[first:], atol=1e-6, rtol=0)
    np.testing.assert_allclose(fs.cov[first:, joints], cov[first:], rtol=1e-5, atol=1e-12)
    # the filter did gate nothing here, so the comparison covers the update path throughout
    assert fs.info["gated"].sum() == 0
    assert fs.info["updates"][1, 6] < fs.info["updates"][1, 5]


def test_fast_path_and_filterpy_reject_the_same_jump():
    streams = make_streams(duration=1.0, sd=0.005, seed=6)
    z = streams[0][2].copy()
    z[15, 10] += [0.0, 0.0, 0.3]                   # a 30 cm single-frame jump of the right wrist
    streams[0] = (streams[0][0], streams[0][1], z) + tuple(streams[0][3:])
    t_out = np.arange(0.0, 1.0, 1 / 30)
    params = no_constraints_no_visibility()
    fs = fuse_streams(streams, t_out, None, params, smooth=True)
    assert fs.info["gated"][0, 10] == 1 and fs.info["gated"].sum() == 1
    pos, _, first = filterpy_reference(streams, t_out, params, smooth=True, joints=[10])
    np.testing.assert_allclose(fs.joints[first:, [10]], pos[first:], atol=1e-6, rtol=0)


@settings(max_examples=25, deadline=None)
@given(dt=st.floats(0.0, 2.0), q=st.floats(0.01, 10.0))
def test_predict_matches_linear_propagation(dt, q):
    rng = np.random.default_rng(7)
    A = rng.normal(size=(2, 6, 6))
    P = A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(6)
    x = rng.normal(size=(2, 6))
    F, Q = transition(dt), process_noise(dt, np.array([q, q]))
    xp, Pp = sp.ukf_predict(x, P, F, Q, sp.merwe_weights(6, 1.0, 2.0, 0.0), 1e-12)
    np.testing.assert_allclose(xp, x @ F.T, atol=1e-10)
    np.testing.assert_allclose(Pp, F @ P @ F.T + Q, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------------------------------
# re-acquisition after an outage (models/motion.toml [reacquisition]; docs/faults.md)

def _outage_then_one_biased_view(bias_m=0.4, joint=10):
    """Both sensors NotTracked over [1, 2) s; then k0 sees ``joint`` pulled ``bias_m`` along lab y
    (an occluded-but-Tracked view) over [2, 2.5) s, k1 sees it right."""
    streams = make_streams(duration=3.5, sd=0.005, seed=3)
    out = []
    for i, (name, t, z, state, pose) in enumerate(streams):
        z, state = z.copy(), state.copy()
        state[(t >= 1.0) & (t < 2.0)] = 0
        if i == 0:
            z[(t >= 2.0) & (t < 2.5), joint] += np.array([0.0, bias_m, 0.0]) @ pose.R
        out.append((name, t, z, state, pose))
    return out


def _with_unconfirmed_sd(params, sd):
    from dataclasses import replace
    return ukf.FusionParams(replace(params.motion, unconfirmed_position_sd=sd), params.noise)


@pytest.mark.parametrize("smooth", [False, True], ids=["filter", "smoother"])
def test_a_joint_reacquired_from_one_biased_view_is_not_silently_wrong(smooth):
    streams = _outage_then_one_biased_view()
    t_out = np.arange(0.0, 3.5, 1 / 30)
    truth = skeleton(t_out)[:, 10]
    back = (t_out >= 2.0) & (t_out < 2.5)
    params = no_constraints_no_visibility()
    fs = fuse_streams(streams, t_out, None, params, smooth=smooth)
    err = np.linalg.norm(fs.joints[:, 10] - truth, axis=-1)
    assert (err[back] <= np.maximum(0.15, 3.5 * fs.sd[back, 10])).all()
    # once the two views agree (k0's bias gone) the joint is confirmed and its sd collapses again
    later = t_out >= 2.8
    assert fs.sd[later, 10].max() < 0.02 and err[later].max() < 0.03
    # the test can fail: without the bookkeeping the biased view wins, its sd a few mm
    old = fuse_streams(streams, t_out, None, _with_unconfirmed_sd(params, 0.0), smooth=smooth)
    err_old = np.linalg.norm(old.joints[:, 10] - truth, axis=-1)
    assert (err_old[back] > np.maximum(0.15, 3.5 * old.sd[back, 10])).any()


def test_reacquisition_bookkeeping_changes_nothing_without_an_outage():
    streams = make_streams(duration=2.0, sd=0.01, seed=4)
    t_out = np.arange(0.0, 2.0, 1 / 30)
    params = ukf.load_params()
    assert params.motion.unconfirmed_position_sd > 0
    a = fuse_streams(streams, t_out, bone_lengths(), params)
    b = fuse_streams(streams, t_out, bone_lengths(), _with_unconfirmed_sd(params, 0.0))
    assert np.array_equal(a.joints, b.joints) and np.array_equal(a.sd, b.sd)


@pytest.mark.parametrize("lag", [False, True])
def test_tick_prior_is_the_prediction_before_the_constraints(lag):
    """TickInfo.prior is the moments predicted to the tick, not touched by the bone constraints the
    tick applies afterwards (with and without the smoother's lag)."""
    streams = make_streams(duration=0.2, sd=0.01, seed=21)
    model = ukf.make_model([s[4] for s in streams], bone_lengths(), ukf.load_params(), track_lag=lag)
    state, _ = ukf.step(None, ukf.Measurement(0.0, 0, streams[0][2][0], streams[0][3][0]), model)
    new, info = ukf.step(state, ukf.Tick(0.02), model)
    np.testing.assert_array_equal(info.prior, mo.predict_moments(state.PX, 0.02, model.predictor))
    assert np.abs(new.x - info.x_prior).max() > 1e-6       # the constraints moved the estimate
