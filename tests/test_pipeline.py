"""The study's pipeline on simulated sessions: alignment against the simulator's truth, the three
combination methods, angles.csv, and the validation tables."""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusekin.errors import AlignmentError
from fusekin.cli import main
from fusekin.io.outputs import read_table
from fusekin.io.session import read_session, write_manifest
from fusekin.pipeline import SessionRun, read_and_align, technique_space
from fusekin.preprocess import resample_cubic
from fusekin.simulate.cohort import simulate_cohort
from fusekin.validate import validate_cohort
from factories import kinect_only_manifest


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    return simulate_cohort("quick", out)


@pytest.fixture(scope="module")
def run(cohort):
    return SessionRun(read_session(cohort[0]))


def truth_of(root):
    return json.loads((root / "truth" / "truth.json").read_text())


def test_alignment_recovers_the_true_sensor_poses_and_clocks(cohort, run):
    truth = truth_of(cohort[0])
    for name, pose in run.alignment.poses.items():
        R = np.array(truth["sensors"][name]["R"])
        t = np.array(truth["sensors"][name]["t"])
        assert np.degrees(Rotation.from_matrix(pose.R @ R.T).magnitude()) < 6.0
        # what matters is the error where the subject stands, ~2.5 m from the sensor
        subject = np.array([2.2, 1.6, 1.0])
        p_cam = R.T @ (subject - t)
        assert np.linalg.norm(pose.apply(p_cam) - subject) < 0.08
    for tr in run.session.trials:
        d = np.load(cohort[0] / "truth" / f"{tr.id}.npz")
        for k in run.session.kinects:
            err = np.median(run.alignment.clocks[(tr.id, k)].to_reference(d[f"{k}_stamp"]) - d[f"{k}_t_ref"])
            assert abs(err) < 0.05, (tr.id, k, err)        # within 1.5 Kinect frames


@pytest.mark.parametrize("method", ["ukf", "select", "single:kinect_left", "single:kinect_right"])
def test_every_method_gives_a_skeleton_near_the_truth(cohort, run, method):
    tr = run.session.trials[0]
    comb = run.combined(tr, method)
    d = np.load(cohort[0] / "truth" / f"{tr.id}.npz")
    est = resample_cubic(comb.t, comb.joints, d["t"])
    err = np.linalg.norm(est - d["joints"], axis=-1)
    assert np.isfinite(comb.joints).mean() > 0.95
    assert np.nanmedian(err) < 0.08
    assert (comb.sd is not None) == (method == "ukf")
    if method == "ukf":
        assert np.isfinite(comb.sd).all() and (comb.sd > 0).all()


def test_fusion_beats_the_worse_single_sensor(cohort, run):
    tr = run.session.trials[0]
    d = np.load(cohort[0] / "truth" / f"{tr.id}.npz")
    rmse = {}
    for m in ["ukf", "single:kinect_left", "single:kinect_right"]:
        c = run.combined(tr, m)
        e = np.linalg.norm(resample_cubic(c.t, c.joints, d["t"]) - d["joints"], axis=-1)
        rmse[m] = np.sqrt(np.nanmean(e ** 2))
    assert rmse["ukf"] < max(rmse["single:kinect_left"], rmse["single:kinect_right"])


def test_angles_cli_writes_mb_and_six_techniques_on_the_reference_clock(cohort, tmp_path, capsys):
    out = tmp_path / "angles.csv"
    assert main(["angles", str(cohort[0]), "--trial", "knee_flexion_r_1", "--fusion", "select",
                 "--out", str(out)]) == 0
    hdr, data = read_table(out)
    assert hdr[0] == "time_s" and "knee_r:MB:xi" in hdr and "knee_r:PM:zeta" in hdr
    # the 7 methods' angles, then (issue 11) the 6 techniques' _sd columns after all of them
    assert len(hdr) == 1 + 10 * 7 * 3 + 10 * 6 * 3
    assert not any(c.endswith("_sd") for c in hdr[:211]) and all(c.endswith("_sd") for c in hdr[211:])
    np.testing.assert_allclose(data[:3, 0], [0.0, 0.01, 0.02], atol=1e-6)
    knee_mb = data[:, hdr.index("knee_r:MB:xi")]
    knee_tp = data[:, hdr.index("knee_r:TP:xi")]
    assert np.nanmin(knee_mb) < -45                          # right knee flexion is negative (FORMATS 6)
    ok = np.isfinite(knee_mb) & np.isfinite(knee_tp)
    assert np.corrcoef(knee_mb[ok], knee_tp[ok])[0, 1] > 0.9


def test_static_trial_angles_are_near_zero(run):
    ta = run.angles(run.session.static, "select")
    mb = ta.angles["MB"]
    assert np.nanmax(np.abs(np.nanmedian(mb, axis=0))) < 5.0


def test_select_without_reference_is_refused_and_ukf_still_runs(cohort, tmp_path):
    s = read_session(cohort[0])
    manifest = kinect_only_manifest(s)
    write_manifest(tmp_path, manifest)
    run = SessionRun(read_session(tmp_path))
    assert run.alignment.frame == "kinect_left camera"
    tr = run.session.trials[0]
    with pytest.raises(AlignmentError, match="needs the marker reference"):
        run.combined(tr, "select")
    comb = run.combined(tr, "ukf")
    assert np.isfinite(comb.joints).all()
    # the second sensor is registered to the first: their joints agree in the first's space
    other = run.alignment.poses["kinect_right"]
    assert other.rms_m < 0.1


def test_alignment_refuses_a_session_without_static(cohort, tmp_path):
    s = read_session(cohort[0])
    manifest = {
        "session": {"subject": s.subject},
        "sensors": {n: {"kind": x.kind, "format": x.format} for n, x in s.sensors.items()},
        "trial": [{"id": t.id, "movement": t.movement, **{k: str(v) for k, v in t.files.items()}}
                  for t in s.trials],
    }
    write_manifest(tmp_path, manifest)
    with pytest.raises(AlignmentError, match="no \\[static\\] trial"):
        read_and_align(read_session(tmp_path))
    assert main(["fuse", str(tmp_path), "--trial", "all", "--method", "ukf", "--out", str(tmp_path / "o")]) == 2


def test_fuse_cli_writes_fused_csv_with_sd(cohort, tmp_path, capsys):
    assert main(["fuse", str(cohort[0]), "--trial", "all", "--method", "ukf", "--out", str(tmp_path)]) == 0
    files = sorted(tmp_path.glob("*_fused.csv"))
    assert [f.name for f in files] == ["knee_flexion_r_1_fused.csv", "shoulder_abduction_r_1_fused.csv"]
    hdr, data = read_table(files[0])
    assert hdr[1:5] == ["SpineBase_x", "SpineBase_y", "SpineBase_z", "SpineBase_sd"]
    assert np.allclose(np.diff(data[:, 0]), 1 / 30, atol=1e-5)
    assert np.isfinite(data[:, 4::4]).all()


def test_validate_writes_table1_and_figures(cohort, tmp_path):
    res = validate_cohort(cohort, tmp_path, fusions=("select", "ukf"), with_sd=False)   # the tables; the band: test_angle_sd
    assert not res["failures"]
    md = res["tables"]["select"]["knee_flexion"]
    assert "| joint | axis | TP | HH | EB | SP | SF | PM |" in md
    assert "n = 2" in md
    for f in ("table1_select_knee_flexion.csv", "table1_ukf_knee_flexion.md", "curves_ukf_knee_flexion.png",
              "records_select.csv", "summary.md"):
        assert (tmp_path / f).is_file(), f
    rows = [r for r in res["aggregated"]["ukf"] if r["movement"] == "knee_flexion" and r["joint"] == "knee_r"
            and r["axis"] == "xi" and r["method"] == "TP" and r["metric"] == "r"]
    assert rows and rows[0]["mean"] > 0.9


def test_technique_space_maps_the_vertical_to_y():
    for v in "xyz":
        M = technique_space(v)
        assert np.allclose(M @ np.eye(3)["xyz".index(v)], [0, 1, 0]) and np.isclose(np.linalg.det(M), 1)


def test_a_broken_trial_does_not_stop_the_others(cohort, tmp_path, capsys):
    import shutil
    root = tmp_path / "S01"
    shutil.copytree(cohort[0], root)
    (root / "knee_flexion_r_1" / "kinect_right.csv").write_text("time_s,x\n0,1\n")
    rc = main(["angles", str(root), "--trial", "all", "--fusion", "ukf", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "knee_flexion_r_1" in err and "kinect_right.csv" in err and "Traceback" not in err
    assert (tmp_path / "out" / "shoulder_abduction_r_1_angles.csv").is_file()


def test_primary_summary_lists_each_movement_once(cohort, tmp_path):
    from fusekin.report.tables import primary_summary_markdown
    res = validate_cohort(cohort[:1], tmp_path, fusions=("select",), with_sd=False)
    md = primary_summary_markdown(res["aggregated"])
    rows = [ln for ln in md.splitlines() if ln.startswith("| knee_flexion")]
    assert len(rows) == 1 and "knee_r xi" in rows[0]
    assert "Primary axis of each movement" in (tmp_path / "summary.md").read_text()
