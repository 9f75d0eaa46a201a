"""Each sensor's systematic error and jitter estimated from the data (fusion/systematic.py, selfcal.py)."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_ukf import POSES, bone_lengths, look_pose, skeleton

from fusekin.errors import FormatError
from fusekin.fusion import ukf
from fusekin.fusion.engine import Stream, fuse_streams
from fusekin.fusion.selfcal import fuse_self_calibrated, sensor_shares, trimmed_ms
from fusekin.fusion.systematic import (
    SystematicModel,
    correct_stream,
    load_systematic_model,
    local_mean_on_grid,
    prior_covariance,
    split_biases,
)
from fusekin.geometry import RigidTransform
from fusekin.models import kinect_model, models_dir

PARAMS = ukf.load_params()
MODEL = load_systematic_model()
T_OUT = np.arange(0.2, 9.8, 1 / 30)


def biased_streams(biases, sds=(0.005, 0.005), poses=POSES, seed=0, duration=10.0, arm=True):
    """Two 30 Hz sensors seeing the synthetic skeleton, each with a constant LAB-space bias (m) and iid
    camera-space jitter of the given sd."""
    rng = np.random.default_rng(seed)
    out = []
    for i, ((R, tc), b, sd) in enumerate(zip(poses, biases, sds)):
        t = np.arange(0.0137 * i, duration, 1 / 30)
        z = (skeleton(t, arm) + np.asarray(b) - tc) @ R + rng.normal(scale=sd, size=(len(t), 25, 3))
        out.append(Stream(f"k{i}", t, z, np.full((len(t), 25), 2, np.int8), RigidTransform(R, tc)))
    return out


# ------------------------------------------------------------------------------------------- the split


def test_equal_priors_split_a_disagreement_in_halves_and_ignore_the_reference_error():
    K, J = 4, 25
    d = np.array([0.04, -0.02, 0.01])
    e0 = np.array([0.3, 0.1, -0.2])                  # the reference's own error: common to both residuals
    means = [np.broadcast_to(d / 2 - e0, (K, J, 3)), np.broadcast_to(-d / 2 - e0, (K, J, 3))]
    n = [np.full((K, J), 1e6)] * 2
    P = [np.broadcast_to(0.02 ** 2 * np.eye(3), (K, J, 3, 3))] * 2
    b = split_biases(means, n, P, MODEL)
    np.testing.assert_allclose(b[0], np.broadcast_to(d / 2, (K, J, 3)), atol=1e-6)
    np.testing.assert_allclose(b[1], np.broadcast_to(-d / 2, (K, J, 3)), atol=1e-6)


def test_a_sensor_without_frames_gets_no_correction_and_no_say():
    K, J = 3, 25
    means = [np.full((K, J, 3), 0.05), np.zeros((K, J, 3))]
    n = [np.full((K, J), 30.0), np.zeros((K, J))]
    P = [np.broadcast_to(0.02 ** 2 * np.eye(3), (K, J, 3, 3))] * 2
    b = split_biases(means, n, P, MODEL)
    np.testing.assert_allclose(b, 0.0, atol=1e-12)   # one view alone cannot see its own bias


def test_line_of_sight_priors_split_along_each_sensors_line_of_sight():
    # sensors looking along lab x and lab y at the origin; each biased along its own line of sight
    model = replace(MODEL, sd=0.002, line_of_sight_sd=0.05)
    ref = np.zeros((1, 1, 3))
    P1 = prior_covariance(ref, [-2.0, 0.0, 0.0], model)
    P2 = prior_covariance(ref, [0.0, -2.0, 0.0], model)
    b1, b2 = np.array([0.03, 0, 0]), np.array([0, -0.02, 0])
    means = [np.broadcast_to(b1, (1, 1, 3)), np.broadcast_to(b2, (1, 1, 3))]
    b = split_biases(means, [np.full((1, 1), 1e6)] * 2, [P1, P2], model)
    np.testing.assert_allclose(b[0, 0, 0], b1, atol=1.5e-3)
    np.testing.assert_allclose(b[1, 0, 0], b2, atol=1.5e-3)


def test_local_mean_of_a_constant_is_the_constant_and_counts_the_frames_in_its_window():
    t = np.arange(0, 10, 1 / 30)
    r = np.full((len(t), 25, 3), 0.01)
    ok = np.ones((len(t), 25), bool)
    ok[100:130, 3] = False                             # one joint without frames for a second
    m, n = local_mean_on_grid(t, r, ok, t, 1.0)
    np.testing.assert_allclose(m[ok], 0.01, rtol=1e-9)
    mid = len(t) // 2
    assert n[mid, 0] == pytest.approx(1.0 * 30 * np.sqrt(2 * np.pi), rel=0.01)   # sqrt(2 pi) sigma / dt
    assert n[115, 3] < n[115, 0] * 0.7


def test_correction_removes_the_lab_bias_in_camera_space():
    (R, tc), = POSES[:1]
    t = np.arange(0, 1, 1 / 30)
    z = (skeleton(t) - tc) @ R
    s = Stream("k0", t, z, np.full((len(t), 25), 2), RigidTransform(R, tc))
    b = np.broadcast_to([0.02, -0.01, 0.03], (len(t), 25, 3))
    c = correct_stream(s._replace(joints=((skeleton(t) + b) - tc) @ R), t, b)
    np.testing.assert_allclose(c.joints, z, atol=1e-12)


# ------------------------------------------------------------------------------------------- end to end


def _rmse(x, t):
    return float(np.sqrt(np.mean(np.sum((x - skeleton(t)) ** 2, axis=-1))))


def test_opposite_biases_are_found_and_removed_where_the_plain_filter_keeps_them():
    # the near sensor is trusted more by the depth-dependent noise model, so the plain filter inherits
    # more of its bias; the truth is the midpoint of the two biased views
    near, far = look_pose([1.8, 1.0, 1.0]), look_pose([3.4, -1.9, 1.0])
    bias = np.array([0.03, -0.02, 0.015])
    streams = biased_streams([bias, -bias], poses=(near, far))
    plain = fuse_streams(streams, T_OUT, bone_lengths(), PARAMS)
    fused = fuse_self_calibrated(streams, T_OUT, bone_lengths(), PARAMS)
    mean = 0.5 * (fuse_streams(streams[:1], T_OUT, bone_lengths(), PARAMS).joints
                  + fuse_streams(streams[1:], T_OUT, bone_lengths(), PARAMS).joints)
    assert _rmse(plain.joints, T_OUT) > 0.012
    assert _rmse(fused.joints, T_OUT) < 0.5 * _rmse(plain.joints, T_OUT)
    assert _rmse(fused.joints, T_OUT) <= _rmse(mean, T_OUT) + 1e-3
    # the reported systematic error per sensor is the bias removed, |b| = 3.9 cm
    for g, v in fused.info["systematic_rms_m"].items():
        np.testing.assert_allclose(v, np.linalg.norm(bias), rtol=0.15, err_msg=g)
    assert fused.info["self_calibration_s"] > 0


def test_disabled_or_one_sensor_is_the_plain_filter():
    streams = biased_streams([[0.02, 0, 0], [-0.02, 0, 0]], duration=3.0)
    t = np.arange(0.2, 2.8, 1 / 30)
    plain = fuse_streams(streams, t, bone_lengths(), PARAMS)
    off = fuse_self_calibrated(streams, t, bone_lengths(), PARAMS, replace(MODEL, enabled=False))
    np.testing.assert_array_equal(off.joints, plain.joints)
    one = fuse_self_calibrated(streams[:1], t, bone_lengths(), PARAMS)
    np.testing.assert_array_equal(one.joints, fuse_streams(streams[:1], t, bone_lengths(), PARAMS).joints)


def test_jitter_of_each_sensor_is_recovered_and_the_noisier_one_weighed_less():
    # white camera-space jitter of 4 and 12 mm per axis, no bias; sensors at the same distance
    streams = biased_streams([[0, 0, 0], [0, 0, 0]], sds=(0.004, 0.012), seed=3)
    fused = fuse_self_calibrated(streams, T_OUT, bone_lengths(), PARAMS)
    for g, v in fused.info["jitter_sd_m"].items():
        np.testing.assert_allclose(v, [0.004, 0.012], rtol=0.2, err_msg=g)
    scale = fused.info["sd_scale"]
    assert scale.shape == (2, 25)
    np.testing.assert_allclose(scale[1] / scale[0], 3.0, rtol=0.25)
    plain = fuse_streams(streams, T_OUT, bone_lengths(), PARAMS)
    assert _rmse(fused.joints, T_OUT) < _rmse(plain.joints, T_OUT)


def test_sensor_shares_keep_the_level_and_split_by_measured_over_modelled():
    km = kinect_model()
    jit = {g: np.array([0.004, 0.012]) for g in km.groups}
    modelled = [{g: 0.01 for g in km.groups}, {g: 0.01 for g in km.groups}]
    s = sensor_shares(jit, modelled)
    np.testing.assert_allclose(s[0] * s[1], 1.0)                  # geometric mean 1: the level stays
    np.testing.assert_allclose(s[1] / s[0], 3.0)
    # a sensor the model already expects to be noisier (farther) is not penalised twice
    modelled[1] = {g: 0.03 for g in km.groups}
    np.testing.assert_allclose(sensor_shares(jit, modelled), 1.0)


def test_trimmed_mean_square_ignores_outliers():
    rng = np.random.default_rng(0)
    x = rng.normal(scale=0.003, size=30000)
    x[:30] = 0.2                                          # 0.1 % single-frame jumps of 20 cm
    assert np.sqrt(np.mean(x ** 2)) > 0.005
    assert np.sqrt(trimmed_ms(x)) == pytest.approx(0.003, rel=0.03)
    assert np.isnan(trimmed_ms(np.array([])))


# --------------------------------------------------------------------------------------------- the model


def test_model_file_section_loads_and_bad_values_are_refused(tmp_path):
    m = load_systematic_model()
    assert m.enabled and m.iterations == 2 and m.window_s == 1.0 and m.sensor_shares
    text = (models_dir() / "noise" / "kinect_v2.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("window_s = 1.0", "window_s = -1.0"))
    with pytest.raises(FormatError, match="bad.toml.*positive"):
        load_systematic_model(str(bad))
    missing = tmp_path / "missing.toml"
    missing.write_text(text.replace("outlier_m = 0.25", ""))
    with pytest.raises(FormatError, match="outlier_m"):
        load_systematic_model(str(missing))
    none = tmp_path / "none.toml"
    none.write_text(text[:text.index("[systematic]")])
    assert not load_systematic_model(str(none)).enabled


# ------------------------------------------------------------------------------------ on the simulator


@pytest.fixture(scope="module")
def simulated_default(tmp_path_factory):
    from fusekin.models import scenarios_dir
    from fusekin.simulate.cohort import simulate_cohort
    work = tmp_path_factory.mktemp("selfcal")
    wrap = work / "default_small.toml"
    wrap.write_text(f'extends = "{(scenarios_dir() / "default.toml").as_posix()}"\n\n[protocol]\n'
                    f'movements = {json.dumps(["knee_flexion", "shoulder_abduction"])}\nrepetitions = 1\n\n'
                    '[truth]\nsystematic = true\n')
    return simulate_cohort(wrap, work / "cohort", subjects=1, seed=5)[0]


def test_self_calibration_recovers_the_simulators_jitter_within_20_percent(simulated_default: Path):
    """Issue 10's bar: the measured jitter per sensor and joint group against the jitter the simulator
    drew (the reported joints minus the true joints minus the truth's systematic error, on the samples
    the truth calls visible), RMS per lab axis."""
    from fusekin.io.session import read_session
    from fusekin.pipeline import SessionRun
    from fusekin.simulate.stats import kinect_in_lab
    from fusekin.simulate.truth import load_trial_truth
    session = read_session(simulated_default)
    run = SessionRun(session)
    km = kinect_model()
    for tr in session.trials:
        if tr.id == session.static.id:
            continue
        est = run.combined(tr, "ukf").info["jitter_sd_m"]
        truth = load_trial_truth(simulated_default, tr.id)
        for s, k in enumerate(session.kinects):
            lab = kinect_in_lab(simulated_default, tr.id, k)
            jit = lab["joints"] - lab["truth"] - truth[f"{k}_systematic"]
            ok = (lab["cls"] == 0) & np.isfinite(jit).all(axis=-1)
            for g, idx in km.groups.items():
                true_sd = np.sqrt(np.mean(jit[:, idx][ok[:, idx]] ** 2))
                assert est[g][s] == pytest.approx(true_sd, rel=0.2), (tr.id, k, g)
