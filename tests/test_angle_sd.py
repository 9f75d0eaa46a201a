"""The angle sd (unscented transform of the joints' covariance, fusekin.angle_sd) and its wiring: the
per-fusion covariance (fusekin.pipeline_sd), the _sd columns of angles.csv and the figures' band."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import fusekin
from fusekin.angle_sd import N_PLUS_KAPPA, angle_sd, joint_sqrt, wrap_deg
from fusekin.angles import euler_unwrapped
from fusekin.io import read
from fusekin.io.outputs import read_output
from fusekin.models import joint_names, kinect_model
from fusekin.kinematics import technique_angles_of

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "session_S01"
JOINTS = joint_names()


@pytest.fixture(scope="module")
def skeleton():
    """Six frames of a real-format Kinect recording (the bundled knee-flexion trial, camera space, every
    joint Tracked), spread over the movement: (6, 25, 3) m."""
    rec = read(EXAMPLE / "knee_flexion_r_1" / "kinect_left.csv.gz")
    ok = np.flatnonzero((rec.state == 2).all(axis=1))
    return rec.joints[ok[:: max(1, len(ok) // 6)][:6]]


def iso(joints, sd_m):
    return np.broadcast_to(sd_m ** 2 * np.eye(3), joints.shape + (3,)).copy()


@pytest.mark.parametrize("sd_m", [0.002, 0.005])
def test_agrees_with_monte_carlo_on_a_skeleton(skeleton, sd_m):
    # 4000 skeletons with independent isotropic joint noise through the same TP angle function; the RMS
    # of their angle deviations from the centre's is what the UT estimates (sampling error ~1 %).
    # Tolerance: 10 % of the Monte-Carlo sd plus 0.1 deg; at 5 mm one angle in the six frames (the
    # elbow's axial rotation near extension, where TP's auxiliary vector nears the segment axis) is more
    # nonlinear than the sigma points see: 98 % within the tolerance, all within 60 %.
    f = technique_angles_of("TP", vertical="y")
    ut = angle_sd(skeleton, iso(skeleton, sd_m), f, memoryless=True)
    rng = np.random.default_rng(3)
    n = 4000
    x = skeleton[None] + rng.normal(0.0, sd_m, (n,) + skeleton.shape)
    a = f(x.reshape(-1, 25, 3)).reshape((n,) + ut.shape)
    mc = np.sqrt(np.mean(wrap_deg(a - f(skeleton)[None]) ** 2, axis=0))
    assert np.isfinite(ut).all() and ut.max() > 1.0
    within = np.abs(ut - mc) <= 0.10 * mc + 0.1
    assert within.all() if sd_m < 0.003 else within.mean() >= 0.98
    np.testing.assert_array_less(np.abs(ut - mc), 0.6 * mc + 0.1)


def test_linear_function_is_exact():
    # angle = a . x (degrees per metre): the UT gives sqrt(a^T C a) for any covariance
    rng = np.random.default_rng(4)
    a = rng.normal(size=(2, 3)) * 100.0
    x = rng.normal(size=(5, 2, 3))
    L = rng.normal(size=(5, 2, 3, 3)) * 0.01
    C = L @ np.swapaxes(L, -1, -2)
    f = lambda j: np.repeat(np.einsum("nkc,kc->n", j, a)[:, None, None], 3, axis=2)   # noqa: E731
    expected = np.sqrt(np.einsum("kc,tkcd,kd->t", a, C, a))
    np.testing.assert_allclose(angle_sd(x, C, f, memoryless=True)[:, 0, 0], expected, rtol=1e-10)


def test_scales_linearly_with_the_joint_sd_for_small_noise(skeleton):
    f = technique_angles_of("TP", vertical="y")
    s1 = angle_sd(skeleton, iso(skeleton, 1e-4), f, memoryless=True)
    s2 = angle_sd(skeleton, iso(skeleton, 2e-4), f, memoryless=True)
    assert s1.min() > 0
    np.testing.assert_allclose(s2 / s1, 2.0, rtol=2e-3)


def test_zero_covariance_gives_zero_sd(skeleton):
    sd = angle_sd(skeleton, np.zeros(skeleton.shape + (3,)), technique_angles_of("TP", vertical="y"),
                  memoryless=True)
    assert sd.shape == (6, 10, 3) and np.all(sd == 0.0)


def test_wrapping_near_180_gives_a_small_sd():
    # a heading of 179.9 deg, through scipy's Euler decomposition and the time unwrapping: sigma points
    # fall on both sides of +-180, and the sd is that of the 1 cm sideways error over 1 m (0.573 deg)
    def heading(j):
        d = j[:, 1] - j[:, 0]
        R = Rotation.from_euler("z", np.arctan2(d[:, 1], d[:, 0])[:, None]).as_matrix()
        return euler_unwrapped(R, "ZXY")[:, None, :]
    th = np.radians(179.9)
    j = np.array([[[0.0, 0.0, 0.0], [np.cos(th), np.sin(th), 0.0]]] * 3)
    C = np.zeros((3, 2, 3, 3))
    C[:, 1] = 1e-4 * np.eye(3)
    sd = angle_sd(j, C, heading)
    np.testing.assert_allclose(sd[:, 0, 0], np.degrees(0.01), rtol=1e-3)


def test_batched_and_series_evaluation_agree(skeleton):
    f = technique_angles_of("TP", vertical="y")
    C = iso(skeleton, 0.003)
    np.testing.assert_allclose(angle_sd(skeleton, C, f, memoryless=True, block=100),
                               angle_sd(skeleton, C, f, memoryless=False), rtol=1e-12, atol=1e-12)


def test_unknown_covariance_poisons_only_the_angles_that_depend_on_the_joint(skeleton):
    C = iso(skeleton, 0.003)
    C[:, kinect_model().index("KneeRight")] = np.nan
    sd = angle_sd(skeleton, C, technique_angles_of("TP", vertical="y"), memoryless=True)
    assert np.isnan(sd[:, JOINTS.index("knee_r")]).all() and np.isnan(sd[:, JOINTS.index("hip_r")]).all()
    assert np.isfinite(sd[:, JOINTS.index("knee_l")]).all() and np.isfinite(sd[:, JOINTS.index("neck")]).all()


def test_joint_sqrt_reproduces_the_covariance_and_the_sigma_weights():
    rng = np.random.default_rng(5)
    L = rng.normal(size=(4, 3, 3))
    C = L @ np.swapaxes(L, -1, -2)
    S = joint_sqrt(C)
    np.testing.assert_allclose(S @ np.swapaxes(S, -1, -2), C, atol=1e-12)
    assert N_PLUS_KAPPA == 3.0          # Julier & Uhlmann's choice for Gaussian inputs


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="joint_cov"):
        angle_sd(np.zeros((2, 25, 3)), np.zeros((2, 25, 3)), lambda j: j)


# ------------------------------------------------------------------ wiring on the bundled session

@pytest.fixture(scope="module")
def run():
    from fusekin.io.session import read_session
    from fusekin.pipeline import SessionRun
    return SessionRun(read_session(EXAMPLE))


def test_fusion_covariances(run):
    from fusekin.align import uncalibrated_sd
    from fusekin.pipeline_sd import fusion_cov
    tr = "knee_flexion_r_1"
    # ukf: the covariance behind fused.csv's _sd
    comb = run.combined(tr, "ukf")
    C = fusion_cov(run, run.trial(tr), "ukf", comb)
    np.testing.assert_allclose(np.sqrt(np.trace(C, axis1=-2, axis2=-1) / 3), comb.sd, rtol=1e-9)
    k1, k2 = run.session.kinects[:2]
    sys = uncalibrated_sd(run.alignment.offsets[k] for k in (k1, k2))[:, None, None] ** 2 * np.eye(3)
    singles = [fusion_cov(run, run.trial(tr), f"single:{k}", run.combined(tr, f"single:{k}")) - sys
               for k in (k1, k2)]
    mean = fusion_cov(run, run.trial(tr), "mean", run.combined(tr, "mean")) - sys
    both = np.isfinite(singles[0]).all(axis=(-2, -1)) & np.isfinite(singles[1]).all(axis=(-2, -1))
    assert both.mean() > 0.9
    np.testing.assert_allclose(mean[both], (singles[0][both] + singles[1][both]) / 4, rtol=1e-12, atol=1e-18)
    # select: per joint the chosen sensor's, where the chosen sensor has the sample
    sel = run.combined(tr, "select")
    Cs = fusion_cov(run, run.trial(tr), "select", sel) - sys
    for j, name in enumerate(kinect_model().joints):
        s = singles[(k1, k2).index(sel.info["choice"][name])][:, j]
        ok = np.isfinite(s).all(axis=(-2, -1))
        np.testing.assert_allclose(Cs[ok, j], s[ok], rtol=1e-12, atol=1e-18)


def test_trial_angles_with_sd_round_trip_and_old_columns_unchanged(run, tmp_path):
    plain = fusekin.trial_angles(run, "shoulder_abduction_r_1", "ukf")
    ang = fusekin.trial_angles(run, "shoulder_abduction_r_1", "ukf", with_sd=True)
    assert set(ang.sd) == {"TP", "HH", "EB", "SP", "SF", "PM"}
    tp = ang.sd["TP"]
    assert tp.shape == ang.values["TP"].shape and np.nanmin(tp) >= 0 and np.isfinite(tp).mean() > 0.95
    p0, p1 = fusekin.write(plain, tmp_path / "a0.csv"), fusekin.write(ang, tmp_path / "a1.csv")
    rows0 = [ln for ln in p0.read_text().splitlines() if not ln.startswith("#")]
    rows1 = [ln for ln in p1.read_text().splitlines() if not ln.startswith("#")]
    # every old column keeps its bytes and place: the sd columns come after them
    assert all(b.startswith(a + ",") for a, b in zip(rows0, rows1, strict=True))
    out = read_output(p1)
    cols, table = ang.table()
    assert out["kind"] == "angles" and out["columns"] == cols
    i = cols.index("shoulder_r:TP:eta_sd")
    np.testing.assert_allclose(out["values"][:, i], np.round(table[:, i], 4), atol=1e-12, equal_nan=True)
    assert any(c.startswith("sd: ") for c in out["comments"])
    assert not any(c.startswith("sd: ") for c in read_output(p0)["comments"])


def test_c3d_of_angles_with_sd_holds_the_angles_only(run, tmp_path):
    ezc3d = pytest.importorskip("ezc3d")
    ang = fusekin.trial_angles(run, "shoulder_abduction_r_1", "single:" + run.session.kinects[0], with_sd=True)
    c = ezc3d.c3d(str(fusekin.write(ang, tmp_path / "a.c3d")))
    labels = c["parameters"]["POINT"]["LABELS"]["value"]
    assert "shoulder_r_TP" in labels and not any(lab.endswith("_sd") for lab in labels)
    assert len(labels) == len(set(labels)) == len(ang.joints) * len(ang.values)


def test_curve_figure_draws_the_sd_band():
    from matplotlib.collections import PolyCollection

    from fusekin.report.figures import SD_BAND_LABEL, curves_figure
    x = np.linspace(0, 1, 101)
    base = -60 * np.sin(np.pi * x)
    curves = {"MB": np.tile(base, (3, 1)), "TP": np.tile(base + 1, (3, 1)), "HH": np.tile(base, (3, 1))}
    sd = {"TP": np.full((3, 101), 2.0)}
    fig = curves_figure(curves, "t", sd=sd)
    tp, hh = fig.axes[0], fig.axes[1]
    bands = [c for c in tp.collections if isinstance(c, PolyCollection) and c.get_label() == SD_BAND_LABEL]
    assert len(bands) == 1 and SD_BAND_LABEL in [t.get_text() for t in tp.get_legend().get_texts()]
    y = bands[0].get_paths()[0].vertices[:, 1]
    np.testing.assert_allclose([y.min(), y.max()], [base.min() + 1 - 4.0, base.max() + 1 + 4.0], atol=1e-9)
    assert not any(c.get_label() == SD_BAND_LABEL for c in hh.collections)      # HH has no sd
    import matplotlib.pyplot as plt
    plt.close(fig)


def test_cli_angles_writes_the_sd_by_default_and_no_sd_leaves_it_out():
    # the bytes of both against the Python API: tests/test_api.py
    from fusekin.cli import build_parser
    args = ["angles", str(EXAMPLE), "--trial", "shoulder_abduction_r_1", "--out", "x.csv"]
    assert build_parser().parse_args(args).no_sd is False
    assert build_parser().parse_args([*args, "--no-sd"]).no_sd is True
