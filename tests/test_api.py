"""The notebook API at the package top: a session in a few lines, trial ids as strings, results that
say their clock, rate, space and units, and the same bytes as the command line."""
import numpy as np
import pytest

import fusekin
from fusekin.cli import main
from fusekin.pipeline import SessionRun

TRIAL = "knee_flexion_r_1"


@pytest.fixture(scope="module")
def run():
    return fusekin.align_session(fusekin.example_session())


def test_top_level_names():
    for name in ("open_session", "trial_ids", "align_session", "fuse_trial", "trial_angles", "write",
                 "example_session", "Fused", "Angles", "FUSIONS"):
        assert name in fusekin.__all__ and getattr(fusekin, name).__doc__, name


def test_subpackages_do_not_shadow_the_api(run):
    import fusekin.align  # noqa: F401  (the subpackages of the same stem are importable and distinct)
    import fusekin.angles  # noqa: F401
    assert callable(fusekin.align_session) and callable(fusekin.trial_angles)


def test_session_run_takes_trial_ids_as_strings(run):
    assert isinstance(run, SessionRun)
    by_id = run.combined(TRIAL, "select")
    by_trial = run.combined(run.session.trial(TRIAL), "select")
    np.testing.assert_array_equal(by_id.joints, by_trial.joints)
    ta = run.angles(TRIAL, "select")
    assert ta.t.shape[0] == 906
    with pytest.raises(KeyError, match="trials: knee_flexion_r_1, shoulder_abduction_r_1"):
        run.combined("nope", "ukf")


def test_docstrings_say_clock_and_rate():
    def words(f):
        return " ".join(f.__doc__.replace("*", "").split())
    assert "30 Hz grid" in words(SessionRun.combined) and "reference clock" in words(SessionRun.combined)
    assert "reference clock, at the reference's frames" in words(SessionRun.angles)
    assert "100 Hz" in words(SessionRun.angles)


def test_fused_result_arrays_times_clock_units(run):
    f = fusekin.fuse_trial(run, TRIAL, "ukf")
    assert f.joints.shape == (272, 25, 3) and f.sd.shape == (272, 25) and f.t.shape == (272,)
    assert np.allclose(np.diff(f.t), 1 / 30) and f.rate_hz == 30.0
    assert (f.clock, f.space, f.units, f.trial, f.fusion) == ("reference", "lab", "m", TRIAL, "ukf")
    assert f.joint_names[17] == "KneeRight"
    # metres in a lab: the subject is within a few metres of the origin, not millimetres
    assert 0.1 < np.nanmax(np.abs(f.joints)) < 10


def test_angles_result_and_table(run):
    a = fusekin.trial_angles(run, "shoulder_abduction_r_1", "select")
    assert a.methods == ["MB", "TP", "HH", "EB", "SP", "SF", "PM"] and a.rate_hz == 100.0
    assert a.sequences["shoulder_r"] == "XZY" and a.axes["shoulder_r"] == ("eta", "xi", "zeta")
    assert a.sequences["knee_r"] == "ZXY" and a.axes["knee_r"] == ("xi", "eta", "zeta")
    cols, table = a.table()
    ta = run.angles("shoulder_abduction_r_1", "select")
    cols2, table2 = ta.table()
    assert cols == cols2
    np.testing.assert_array_equal(table, table2)
    k = cols.index("shoulder_r:TP:eta")
    np.testing.assert_array_equal(table[:, k], a.of("shoulder_r", "TP")[:, 0])


def test_api_write_gives_the_command_line_bytes(run, tmp_path, capsys):
    ex = str(fusekin.example_session())
    fusekin.write(fusekin.fuse_trial(run, TRIAL, "ukf"), tmp_path / "api_fused.csv")
    assert main(["fuse", ex, "--trial", TRIAL, "--fusion", "ukf", "--out", str(tmp_path / "cli_fused.csv")]) == 0
    assert (tmp_path / "api_fused.csv").read_bytes() == (tmp_path / "cli_fused.csv").read_bytes()
    # the command writes each angle's sd by default (with_sd=True), --no-sd the plain angles
    fusekin.write(fusekin.trial_angles(run, TRIAL, "select", with_sd=True), tmp_path / "api_angles.csv")
    assert main(["angles", ex, "--trial", TRIAL, "--out", str(tmp_path / "cli_angles.csv")]) == 0
    assert (tmp_path / "api_angles.csv").read_bytes() == (tmp_path / "cli_angles.csv").read_bytes()
    fusekin.write(fusekin.trial_angles(run, TRIAL, "select"), tmp_path / "api_plain.csv")
    assert main(["angles", ex, "--trial", TRIAL, "--no-sd", "--out", str(tmp_path / "cli_plain.csv")]) == 0
    assert (tmp_path / "api_plain.csv").read_bytes() == (tmp_path / "cli_plain.csv").read_bytes()


def test_open_session_error_is_one_line(tmp_path):
    with pytest.raises(fusekin.FormatError, match="session.toml"):
        fusekin.open_session(tmp_path)
