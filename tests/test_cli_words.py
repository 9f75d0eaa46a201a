"""Clear words: every mistake and confusion a new user met (issue 14, "Found") and its new answer."""
import io
import math
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

import fusekin
from fusekin.cli import build_parser, main
from fusekin.cli.commands import _trial_error
from fusekin.io.outputs import read_output
from fusekin.progress import ProgressBar
from fusekin.report.tables import mean_sd

REPO = Path(__file__).resolve().parents[1]
EX = str(REPO / "examples" / "session_S01")
TRIALS = ["knee_flexion_r_1", "shoulder_abduction_r_1"]


def _subparsers(parser):
    return parser._subparsers._group_actions[0].choices


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    """fuse and angles --trial all on the example, once for the module (their stdout kept)."""
    d = tmp_path_factory.mktemp("words")
    res = {}
    for cmd, extra in (("fuse", ["--fusion", "ukf"]), ("angles", ["--fusion", "ukf"])):
        out = io.StringIO()
        import contextlib
        with contextlib.redirect_stdout(out):
            assert main([cmd, EX, "--trial", "all", *extra, "--out", str(d / cmd)]) == 0
        res[cmd] = (d / cmd, out.getvalue())
    return res


# ---- documentation in the repository

def test_help_points_to_docs_in_the_repository_not_formats_md():
    text = build_parser().format_help()
    assert "FORMATS.md" not in text
    for doc in re.findall(r"docs/[\w\-]+\.\w+", text):
        assert (REPO / doc).is_file(), doc
    assert "docs/formats.md" in text and "docs/bring-your-own-lab.md" in text and "simulated" in text
    for name, sp in _subparsers(build_parser()).items():
        assert "FORMATS.md" not in sp.format_help().replace("FORMATS sec.", ""), name


def test_readme_links_docs_and_says_the_example_is_simulated():
    readme = (REPO / "README.md").read_text()
    for doc in ("docs/formats.md", "docs/bring-your-own-lab.md", "docs/tutorial.py"):
        assert f"]({doc})" in readme and (REPO / doc).is_file()
    assert "../shared/spec/FORMATS.md" not in readme
    assert re.search(r"bundled example[^.]*simulated", readme)


def test_folder_without_manifest_points_to_the_guide(tmp_path, capsys):
    (tmp_path / "notoml").mkdir()
    assert main(["align", str(tmp_path / "notoml")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "session.toml: file not found" in err and "docs/bring-your-own-lab.md" in err


# ---- typos found before any work, with the choices listed

FUSIONS = ("ukf", "select", "single:SENSOR")


@pytest.mark.parametrize("argv, bad, choices", [
    (["fuse", EX, "--method", "kalman", "--trial", "all", "--out", "x"], "'kalman'", FUSIONS),
    (["angles", EX, "--fusion", "UKF", "--trial", "all", "--out", "x"], "'UKF'", FUSIONS),
    (["validate", EX, "--fusion", "select,ukff", "--out", "x"], "'ukff'", FUSIONS),
    (["angles", EX, "--fusion", "single:", "--trial", "all", "--out", "x"], "'single:'", FUSIONS),
    (["fuse", EX, "--filter", "kalman", "--trial", "all", "--out", "x"], "'kalman'", ("wavelet", "butterworth")),
    (["fuse", EX, "--trial", "all", "--format", "mot", "--out", "x"], "'mot'", ("csv", "c3d", "trc")),
])
def test_typos_are_refused_by_argparse_with_the_choices(argv, bad, choices, capsys):
    t0 = time.monotonic()
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)              # parsing alone: nothing read, nothing aligned
    assert e.value.code == 2 and time.monotonic() - t0 < 1.0
    err = capsys.readouterr().err
    assert bad in err and all(c in err for c in choices)


def test_unknown_sensor_and_trial_refused_before_alignment(tmp_path, capsys, monkeypatch):
    import fusekin.pipeline as pipeline

    def no_alignment(*a, **k):
        raise AssertionError("aligned before checking the arguments")
    monkeypatch.setattr(pipeline.SessionRun, "__init__", no_alignment)
    assert main(["fuse", EX, "--trial", TRIALS[0], "--fusion", "single:K9", "--out", str(tmp_path / "f.csv")]) == 2
    err = capsys.readouterr().err
    assert "no Kinect 'K9'" in err and "kinect_left, kinect_right" in err
    assert main(["angles", EX, "--trial", "nope", "--out", str(tmp_path / "a.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("session.toml") == 1 and ", ".join(TRIALS) in err


def test_missing_trial_lists_the_trials(tmp_path, capsys):
    for cmd in ("fuse", "angles", "export-mcap"):
        assert main([cmd, EX, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert "--trial" in err and ", ".join(TRIALS) in err, cmd


def test_one_name_for_the_combination_old_spelling_kept(tmp_path):
    p = build_parser()
    for cmd in ("fuse", "angles", "validate"):
        a = p.parse_args([cmd, EX, "--fusion", "select", "--out", "o"] + (["--trial", "all"] if cmd != "validate" else []))
        b = p.parse_args([cmd, EX, "--method", "select", "--out", "o"] + (["--trial", "all"] if cmd != "validate" else []))
        assert a.fusion == b.fusion and "select" in (a.fusion if cmd == "validate" else [a.fusion])


# ---- messages that name each thing once

def test_trial_named_once():
    assert _trial_error("k1", Exception("trial k1: selection needs the marker reference")) == \
        "fusekin: error: trial k1: selection needs the marker reference"
    assert _trial_error("k1", Exception("file x.csv: bad row")) == "fusekin: error: trial k1: file x.csv: bad row"


def test_trial_named_once_on_a_real_failure(tmp_path, capsys):
    """select on a trial without its reference: the library's message names the trial; the CLI does not
    name it again."""
    sess = tmp_path / "S01"
    shutil.copytree(EX, sess)
    toml = (sess / "session.toml").read_text()
    toml = toml.replace('reference = "knee_flexion_r_1/qualisys.tsv.gz"\n', "")
    (sess / "session.toml").write_text(toml)
    assert main(["fuse", str(sess), "--trial", "knee_flexion_r_1", "--fusion", "select",
                 "--out", str(tmp_path / "f.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("knee_flexion_r_1") == 1 and err.startswith("fusekin: error: trial knee_flexion_r_1:")


def test_gated_measurements_explained(outputs):
    _, out = outputs["fuse"]
    lines = out.strip().splitlines()
    assert len(lines) == 2
    m = re.search(r"\((\d+) of (\d+) joint measurements gated: rejected as outliers by the filter's chi-square test\)",
                  lines[0])
    assert m and 0 < int(m.group(1)) < int(m.group(2))


def test_align_numbers_consistent_and_explained(capsys):
    assert main(["align", EX]) == 0
    out = capsys.readouterr().out
    blocks = re.findall(r"static registration, per joint \(RMS ([\d.]+) mm\):\n((?:    \S+ +[\d.]+ mm\n)+)", out)
    assert len(blocks) == 2
    for rms, body in blocks:
        vals = [float(v) for v in re.findall(r"([\d.]+) mm", body)]
        # the printed RMS is the RMS of the printed per-joint values (to their rounding)
        assert float(rms) == pytest.approx(math.sqrt(np.mean(np.square(vals))), abs=0.06)
        assert min(vals) <= float(rms) <= max(vals)
    assert len(re.findall(r"final fit: RMS [\d.]+ mm over 15 joints", out)) == 2
    help_text = _subparsers(build_parser())["align"].format_help()
    for words in ("final fit", "20 mm", "confidence", "0.2", "static trials"):
        assert words in " ".join(help_text.split()), words


def test_no_plus_minus_nan_with_one_subject():
    assert mean_sd(1.0, float("nan"), 2) == "1.00"
    assert mean_sd(0.5, 0.25, 2) == "0.50 ± 0.25"


# ---- inspect reads every file fusekin writes

def test_inspect_reads_fused_and_angles_csv(outputs, capsys):
    for cmd, what in (("fuse", "fused_csv"), ("angles", "angles_csv")):
        folder, _ = outputs[cmd]
        for f in sorted(folder.iterdir()):
            assert main(["inspect", str(f)]) == 0
            out = capsys.readouterr().out
            assert f"format {what} (a fusekin output)" in out and "problem" not in out
    assert main(["inspect", str(outputs["fuse"][0] / "knee_flexion_r_1_fused.csv"), "--json"]) == 0
    import json
    s = json.loads(capsys.readouterr().out)
    assert s["joints_with_sd"] == 25 and s["rate_hz"] == pytest.approx(30.0, rel=1e-4)


# ---- units and the Euler sequence in the headers' comment lines

def test_units_and_sequences_in_comment_lines(outputs):
    o = read_output(outputs["fuse"][0] / "knee_flexion_r_1_fused.csv")
    assert any(c.startswith("units:") and "_sd m" in c for c in o["comments"])
    a = read_output(outputs["angles"][0] / "shoulder_abduction_r_1_angles.csv")
    assert any(c.startswith("units:") and "deg" in c for c in a["comments"])
    seq = [c for c in a["comments"] if c.startswith("euler:")]
    assert seq and "XZY (eta, xi, zeta): shoulder_r shoulder_l" in seq[0] and "ZXY (xi, eta, zeta)" in seq[0]
    # and the columns agree with the sequence the comment names
    assert a["columns"].index("shoulder_r:TP:eta") < a["columns"].index("shoulder_r:TP:xi")


# ---- names: simulate's scenarios, the MCAP file names, the two-sensor MCAP offline

def test_simulate_help_lists_every_bundled_scenario():
    text = _subparsers(build_parser())["simulate"].format_help()
    for name in ("default", "quick", "wide", "sensor_specific"):
        assert name in text


def test_mcap_names_documented():
    doc = (REPO / "docs" / "formats.md").read_text()
    assert "<trial>_skeleton.mcap" in doc and "<trial>_fused.csv" in doc and "<trial>_angles.csv" in doc


def test_fuse_two_sensor_mcap_offline(tmp_path, capsys):
    mc = tmp_path / "k.mcap"
    assert main(["export-mcap", EX, "--trial", TRIALS[0], "--out", str(mc)]) == 0
    assert main(["fuse", str(mc), "--out", str(tmp_path / "f.csv")]) == 0
    gated = re.search(r"\((\d+) of", capsys.readouterr().out.splitlines()[-1])
    assert gated and int(gated.group(1)) > 0
    o = read_output(tmp_path / "f.csv")
    assert any("2 sensors (kinect_left, kinect_right)" in c for c in o["comments"])
    # the same frames, poses and bone lengths as the session's ukf: the same skeleton, on the stream's
    # own 30 Hz grid (from its first frame), compared by interpolation where both exist
    run = fusekin.align_session(EX)
    ref = fusekin.fuse_trial(run, TRIALS[0], "ukf")
    j = o["values"].reshape(len(o["t"]), 25, 4)[..., :3]
    inside = (o["t"] > ref.t[0]) & (o["t"] < ref.t[-1])
    assert inside.sum() > 200
    ref_at = np.stack([[np.interp(o["t"][inside], ref.t, ref.joints[:, k, c]) for c in range(3)]
                       for k in range(25)]).transpose(2, 0, 1)
    d = np.linalg.norm(j[inside] - ref_at, axis=-1)
    assert np.nanmedian(d) < 0.005


# ---- --quiet everywhere, progress in a log

def test_quiet_on_every_command():
    parser = build_parser()
    subs = dict(_subparsers(parser))
    subs.update({f"study {k}": v for k, v in _subparsers(subs.pop("study")).items()})
    for name, sp in subs.items():
        assert any("--quiet" in a.option_strings for a in sp._actions), name


def test_progress_in_a_log_prints_done_failed_and_time_left():
    log = io.StringIO()                      # not a terminal
    p = ProgressBar("trials", stream=log, interval_s=0.05)
    p(1, 4)                                  # within the first interval: silent
    time.sleep(0.06)
    p(2, 4, failed=1)
    p(3, 4, failed=1)                        # within the interval after the last line: silent
    time.sleep(0.06)
    p(4, 4, failed=1)
    lines = log.getvalue().splitlines()
    assert len(lines) == 2 and "\r" not in log.getvalue()
    assert re.match(r"trials: 2/4 done, 1 failed, \d+ s elapsed, about \d+ s left$", lines[0])
    assert re.match(r"trials: 4/4 done, 1 failed, \d+ s elapsed$", lines[1])
    quiet = io.StringIO()
    ProgressBar("x", stream=quiet, enabled=False, interval_s=0)(1, 1)
    assert quiet.getvalue() == ""


def test_python_dash_m_fusekin():
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "fusekin", "--version"], capture_output=True, text=True,
                       env={**__import__("os").environ, "PYTHONPATH": str(REPO / "src")})
    assert r.returncode == 0 and r.stdout.strip() == f"fusekin {fusekin.__version__}"


def test_validate_prints_a_short_summary_and_writes_the_tables(tmp_path, capsys):
    assert main(["validate", EX, "--fusion", "select,ukf", "--out", str(tmp_path), "--no-sd"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0].startswith("Pearson r on each movement's primary axis") and len(out) == 6
    assert "| knee_flexion | knee_r xi |" in out[4] and out[-1].startswith(f"wrote 15 files to {tmp_path}")
    assert "± nan" not in (tmp_path / "summary.md").read_text()
    assert (tmp_path / "table1_ukf_knee_flexion.md").is_file()
