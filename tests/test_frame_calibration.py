"""Segment-frame calibration (fusekin.frames.calibration, fusekin.kinematics) and the limb-plane axial
frames (fusekin.frames.axial): known rotations recovered, zero angles in the neutral pose, the residual,
the hand-over's continuity, the CLI's refusal of `mb` without markers, and `none` unchanged."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusekin.angles import joint_angles
from fusekin.cli import main
from fusekin.frames.axial import blend_frames, handover_weight
from fusekin.frames.calibration import (apply_offsets, body_frame, estimate_offsets, mean_rotation,
                                        rotation_angle_deg, still_frames)
from fusekin.frames.kinect import kinect_segment_frames
from fusekin.io import read
from fusekin.kinematics import frame_calibration, technique_angles
from fusekin.models import body_model, joint_names, kinect_model

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "session_S01"
KM = kinect_model()
J = KM.index


def _rot(n, rng, scale=1.0):
    return Rotation.from_rotvec(rng.normal(scale=scale, size=(n, 3))).as_matrix()


@pytest.fixture(scope="module")
def standing():
    """One standing Kinect skeleton (25, 3) m: the mean Tracked frame of the example's static trial,
    rotated so that the lab vertical z becomes y (the techniques' space)."""
    rec = read(EXAMPLE / "static" / "kinect_left.csv.gz")
    j = np.nanmean(np.where((rec.state == 2)[..., None], rec.joints, np.nan), axis=0)
    assert np.isfinite(j).all()
    return j


def test_estimate_offsets_recovers_a_known_constant_rotation(rng):
    N, S = 40, 11
    Rk = _rot(N * S, rng).reshape(N, S, 3, 3)
    C = _rot(S, rng)
    cal = estimate_offsets(Rk, Rk @ C)
    assert np.allclose(cal.offset, C, atol=1e-12)
    assert np.all(cal.residual_deg < 1e-5) and np.all(cal.n_frames == N)
    # applied to other frames, the calibration turns them by exactly C
    R2 = _rot(5 * S, rng).reshape(5, S, 3, 3)
    assert np.allclose(apply_offsets(R2, cal.offset), R2 @ C)


def test_residual_is_zero_for_a_constant_offset_and_grows_with_a_known_wobble(rng):
    N = 60
    Rk = _rot(N, rng).reshape(N, 1, 3, 3)
    C = _rot(1, rng)
    res = []
    for a in (0.0, 2.0, 5.0):
        # +-a degrees about a fixed axis, alternating: the mean is C, every frame a degrees from it
        wob = Rotation.from_rotvec(np.outer(np.tile([1.0, -1.0], N // 2) * np.radians(a), [0.6, 0.0, 0.8])).as_matrix()
        cal = estimate_offsets(Rk, Rk @ C @ wob[:, None])
        assert np.allclose(cal.offset[0], C, atol=1e-9)
        res.append(cal.residual_deg[0])
    assert res[0] < 1e-5 and res[1] == pytest.approx(2.0, abs=1e-6) and res[2] == pytest.approx(5.0, abs=1e-6)


def test_segments_without_target_stay_uncalibrated(rng):
    Rk = _rot(10 * 2, rng).reshape(10, 2, 3, 3)
    target = Rk.copy()
    target[:, 1] = np.nan
    cal = estimate_offsets(Rk, target)
    assert np.allclose(cal.offset[1], np.eye(3)) and np.isnan(cal.residual_deg[1]) and cal.n_frames[1] == 0


def test_mean_rotation_is_the_chordal_mean():
    R = np.concatenate([Rotation.from_euler("x", [[10], [20], [30]], degrees=True).as_matrix(),
                        np.full((1, 3, 3), np.nan)])
    assert np.allclose(mean_rotation(R), Rotation.from_euler("x", [20], degrees=True).as_matrix())
    assert np.isnan(mean_rotation(np.full((2, 3, 3), np.nan))).all()


def test_neutral_gives_zero_angles_on_the_static_pose_itself(standing, rng):
    # the static pose with 3 mm of noise per joint: calibrated, every angle is zero up to the residual
    joints = standing[None] + rng.normal(scale=0.003, size=(30, 25, 3))
    for m in ("TP", "EB", "SF"):
        cal = frame_calibration(joints, "neutral", methods=(m,))[m]
        raw = technique_angles(joints, m)
        a = technique_angles(joints, m, cal.offset, axial=True)
        assert np.nanmax(np.abs(raw)) > 5.0            # uncalibrated, the standing pose is not zero
        assert np.nanmax(np.abs(np.nanmean(a, axis=0))) < 0.5
        assert np.nanmax(np.abs(a)) < 4 * np.nanmax(cal.residual_deg) + 1.0
    # without noise, exactly zero
    exact = np.repeat(standing[None], 3, axis=0)
    cal = frame_calibration(exact, "neutral", methods=("TP",))["TP"]
    assert np.abs(technique_angles(exact, "TP", cal.offset, axial=True)).max() < 1e-6
    assert np.all(cal.residual_deg[np.isfinite(cal.residual_deg)] < 1e-5)


def test_body_frame_is_anatomical(standing):
    R = body_frame(standing[None], body_model())[0]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    # techniques' space: y up; the subject's right is from HipLeft to HipRight
    assert R[1, 1] > 0.95
    right = standing[J("HipRight")] - standing[J("HipLeft")]
    assert R[:, 2] @ right / np.linalg.norm(right) > 0.95


def _arm(standing, flex_deg: float, rot_deg: float):
    """The standing skeleton with the right upper arm hanging straight down (the techniques' y up), the
    elbow flexed ``flex_deg`` forward and the arm then rotated ``rot_deg`` about its long axis (positive:
    internal, the forearm toward the body); hand, hand tip and thumb follow the forearm rigidly."""
    j = standing.copy()
    sh = j[J("ShoulderRight")]
    down = np.array([0.0, -1.0, 0.0])
    elbow = sh + 0.30 * down
    bf = body_frame(standing[None], body_model())[0]
    anterior = bf[:, 0]
    fwd = np.cos(np.radians(flex_deg)) * down + np.sin(np.radians(flex_deg)) * anterior
    # internal rotation: about the long axis pointing up (zeta), by the right-hand rule a positive angle
    spin = Rotation.from_rotvec(np.radians(rot_deg) * -down).as_matrix()
    fwd = spin @ fwd
    j[J("ElbowRight")] = elbow
    j[J("WristRight")] = elbow + 0.25 * fwd
    j[J("HandRight")] = elbow + 0.32 * fwd
    j[J("HandTipRight")] = elbow + 0.40 * fwd
    j[J("ThumbRight")] = elbow + 0.30 * fwd + 0.04 * (spin @ bf[:, 2])      # lateral of the hand
    return j


def test_forearm_plane_recovers_a_known_axial_rotation(standing):
    sh = joint_names().index("shoulder_r")
    base = np.stack([_arm(standing, 90.0, 0.0)])
    for rot in (-40.0, 25.0, 60.0):
        moved = np.stack([_arm(standing, 90.0, rot)])
        a0 = technique_angles(base, "TP", axial=True)[0, sh]
        a1 = technique_angles(moved, "TP", axial=True)[0, sh]
        # ZXY: xi, eta, zeta; the arm's flexion and abduction unchanged, its rotation seen in full
        assert a1[2] - a0[2] == pytest.approx(rot, abs=0.5)
        assert abs(a1[0] - a0[0]) < 0.5 and abs(a1[1] - a0[1]) < 0.5
        # today's frame (the shoulder line) does not see it
        r0 = technique_angles(base, "TP")[0, sh]
        r1 = technique_angles(moved, "TP")[0, sh]
        assert abs(r1[2] - r0[2]) < 0.5


def test_handover_is_continuous_across_the_threshold(standing):
    sh = joint_names().index("shoulder_r")
    flex = np.arange(0.0, 90.01, 0.25)
    arms = np.stack([_arm(standing, f, 40.0) for f in flex])
    zeta = technique_angles(arms, "TP", axial=True)[:, sh, 2]
    assert np.isfinite(zeta).all()
    steps = np.abs(np.diff(zeta))
    # 40 degrees handed over across the 30-degree ramp: about 0.33 deg per 0.25-deg step, no jump
    assert steps.max() < 1.0
    lo, hi = body_model()["axial"]["ramp_deg"]
    assert zeta[flex <= lo - 3] == pytest.approx(zeta[0], abs=0.5)      # today's frame below the ramp
    # above it the plane's frame: the 40 degrees in full against the unrotated arm at the same flexion
    ref = technique_angles(np.stack([_arm(standing, 90.0, 0.0)]), "TP", axial=True)[0, sh, 2]
    assert zeta[-1] - ref == pytest.approx(40.0, abs=0.5)


def test_blend_frames_end_points_and_nearest_rotation(rng):
    A, B = _rot(4, rng), _rot(4, rng)
    w = np.array([0.0, 1.0, 0.5, 0.25])
    out = blend_frames(A, B, w)
    assert np.array_equal(out[0], A[0]) and np.array_equal(out[1], B[1])
    assert np.allclose(out[2:] @ np.swapaxes(out[2:], -1, -2), np.eye(3))
    assert np.allclose(handover_weight([10, 30, 45, 60, 90, np.nan], 30, 60), [0, 0, 0.5, 1, 1, 0])
    with pytest.raises(ValueError):
        handover_weight([1.0], 60, 30)


def test_axial_is_off_by_default_and_only_for_tp(standing, rng):
    joints = standing[None] + rng.normal(scale=0.01, size=(5, 25, 3))
    joints[:, J("WristRight")] = joints[:, J("ElbowRight")] + [0.0, 0.0, 0.25]      # elbow flexed 90
    for m in ("TP", "EB"):
        plain = kinect_segment_frames(joints, m).R
        assert np.array_equal(technique_angles(joints, m), joint_angles(plain))
    assert not np.array_equal(kinect_segment_frames(joints, "TP", axial=True).R, kinect_segment_frames(joints, "TP").R)
    assert np.array_equal(kinect_segment_frames(joints, "EB", axial=True).R, kinect_segment_frames(joints, "EB").R)


def test_still_frames_finds_the_rest_at_the_start(rng):
    fs = 30.0
    t = np.arange(90) / fs
    j = np.zeros((90, 25, 3)) + rng.normal(scale=0.001, size=(90, 25, 3))
    j[:, :, 0] += np.where(t > 0.5, 0.5 * (t - 0.5), 0.0)[:, None]       # still, then 0.5 m/s
    n = still_frames(j, fs, 0.3, 0.2, 1.0)
    assert 13 <= n <= 17
    assert still_frames(j + 10.0 * t[:, None, None], fs, 0.3, 0.2, 1.0) == 6     # never still: the minimum
    assert rotation_angle_deg(np.eye(3)) == 0.0


def _without_reference(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    toml = dst / "session.toml"
    text = toml.read_text().replace('[sensors.reference]\nkind = "qualisys"\nformat = "qtm_tsv"\n', "")
    toml.write_text("\n".join(ln for ln in text.splitlines() if not ln.startswith("reference =")) + "\n")
    return dst


def test_cli_refuses_mb_without_markers(tmp_path, capsys):
    ses = _without_reference(EXAMPLE, tmp_path / "noref")
    assert main(["angles", str(ses), "--trial", "knee_flexion_r_1", "--fusion", "ukf", "--frame-calibration", "mb",
                 "--out", str(tmp_path / "a.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "session.toml" in err and "--frame-calibration mb" in err
    assert not (tmp_path / "a.csv").exists()


def test_angles_with_a_calibration_write_both_and_none_is_unchanged(tmp_path):
    from fusekin.io.outputs import read_table

    out_none, out_cal = tmp_path / "none.csv", tmp_path / "mb.csv"
    args = ["angles", str(EXAMPLE), "--trial", "knee_flexion_r_1", "--fusion", "ukf", "--quiet", "--no-sd"]
    assert main(args + ["--out", str(out_none)]) == 0
    assert main(args + ["--out", str(out_cal), "--frame-calibration", "mb"]) == 0
    assert main(args + ["--out", str(tmp_path / "none2.csv"), "--frame-calibration", "none"]) == 0
    assert (tmp_path / "none2.csv").read_bytes() == out_none.read_bytes()
    text = out_cal.read_text()
    assert "frame calibration mb" in text and "TP_mb residual" in text
    (ca, a), (cb, b) = read_table(out_none), read_table(out_cal)
    assert "knee_r:TP_mb:xi" in cb and set(ca) <= set(cb)
    assert np.array_equal(a[:, ca.index("knee_r:TP:xi")], b[:, cb.index("knee_r:TP:xi")], equal_nan=True)
    # the calibrated knee flexion is the raw one shifted (about) by a constant: still the same curve
    raw, cal = b[:, cb.index("knee_r:TP:xi")], b[:, cb.index("knee_r:TP_mb:xi")]
    ok = np.isfinite(raw) & np.isfinite(cal)
    assert ok.mean() > 0.9 and np.corrcoef(raw[ok], cal[ok])[0, 1] > 0.99


def test_validate_and_compare_show_calibrated_beside_raw(tmp_path):
    from fusekin.compare import compare_cohort
    from fusekin.validate import validate_cohort

    res = validate_cohort([EXAMPLE], tmp_path / "v", fusions=("ukf",), frame_calibration="mb", with_sd=False)
    summary = (tmp_path / "v" / "summary.md").read_text()
    assert "Segment-frame calibration (mb)" in summary and "| TP |" in summary
    head = next(ln for ln in summary.splitlines() if ln.startswith("| movement"))
    assert "| TP ukf | TP_mb ukf | HH ukf |" in head                    # side by side
    rows = {(r["movement"], r["method"]): r for r in res["aggregated"]["ukf"]
            if r["joint"] == "knee_r" and r["axis"] == "xi" and r["metric"] == "rmse"}
    # knee flexion: the calibration removes the constant offset, so TP's RMSE falls
    assert rows[("knee_flexion", "TP_mb")]["mean"] < rows[("knee_flexion", "TP")]["mean"]
    compare_cohort([EXAMPLE], tmp_path / "c", methods=["ukf"], frame_calibration="mb", figures=False)
    lines = [ln for p in sorted((tmp_path / "c").glob("table1_r_knee_flexion.csv")) for ln in p.read_text().splitlines()]
    i = next(k for k, ln in enumerate(lines) if ln.startswith("knee_r,xi,TP_mb,"))
    assert lines[i - 1].startswith("knee_r,xi,TP,")                          # right after the raw TP row


def test_continuous_axis_only_frames_keep_the_calibration_across_trials(standing, rng):
    # a static trial and a "movement" trial in the same pose, each with its own noise: with continuous
    # tangents seeded from the static pose, the neutral calibration of every axis-only technique still
    # gives (about) zero angles in the second trial, wherever that technique's own switch lies
    static = standing[None] + rng.normal(scale=0.003, size=(30, 25, 3))
    again = standing[None] + rng.normal(scale=0.003, size=(30, 25, 3))
    for m in ("HH", "EB", "SP", "SF", "PM"):
        cal = frame_calibration(static, "neutral", methods=(m,), continuous=True)[m]
        assert cal.seeds is not None and cal.seeds.shape == (11, 3)
        a = technique_angles(again, m, cal.offset, continuous=True, axial=True, seeds=cal.seeds)
        assert np.nanmax(np.abs(np.nanmean(a, axis=0))) < 1.0, m
