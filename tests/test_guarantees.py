"""docs/guarantees.md, one test per promise (issue 13, items 2, 3, 4 and 6): each reproduces a fault the
issue measured and checks the one-line refusal (exit 2) or the honest result that replaced the
traceback, hang or write outside --out."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fusekin import FormatError, FormatWarning
from fusekin.cli import main
from fusekin.errors import OutputError
from fusekin.geometry import RigidTransform
from fusekin.io.common import LIMITS
from fusekin.io.output_paths import atomic_output
from fusekin.io.kinect_csv import read_kinect_csv, write_kinect_csv
from fusekin.io.mcap import SensorStream, write_skeleton_mcap
from fusekin.io.session import read_session
from fusekin.recording import KinectRecording

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "session_S01"


def _rec(n=40, t0=10.0):
    rng = np.random.default_rng(5)
    j = rng.normal(scale=0.3, size=(n, 25, 3)) + [0, 0, 2.5]
    return KinectRecording(t=t0 + np.arange(n) / 30, joints=j, state=np.full((n, 25), 2, np.int8))


def _csv(tmp_path, rec=None, name="k.csv") -> Path:
    return write_kinect_csv(tmp_path / name, rec or _rec(), precision=None)


def _edit(path: Path, line: int, field: int, value: str) -> Path:
    lines = path.read_text().splitlines()
    f = lines[line].split(",")
    f[field] = value
    lines[line] = ",".join(f)
    path.write_text("\n".join(lines) + "\n")
    return path


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    return err


# ------------------------------------------------------------------------- 2. bounded times and rates

def test_a_one_million_second_jump_is_refused_naming_the_file_and_span(tmp_path, capsys):
    # the clock jumps forward 1e6 s and goes on from there: a span the output grid must not be built for
    p = _csv(tmp_path)
    lines = p.read_text().splitlines()
    for i in range(30, len(lines)):
        f = lines[i].split(",")
        f[0] = repr(float(f[0]) + 1e6)
        lines[i] = ",".join(f)
    p.write_text("\n".join(lines) + "\n")
    assert main(["fuse", str(p), "--out", str(tmp_path / "f.csv")]) == 2
    err = _err(capsys)
    assert str(p) in err and "spans 1e+06 s" in err and not (tmp_path / "f.csv").exists()


def test_one_stamp_a_million_seconds_ahead_is_refused_as_a_clock_jump(tmp_path, capsys):
    # one row stamped 1e6 s ahead, the stream going on from before it: the clock-jump policy refuses
    # it with the line (docs/faults.md); nothing is built for the span
    p = _edit(_csv(tmp_path), 30, 0, "1000010.5")
    assert main(["fuse", str(p), "--out", str(tmp_path / "f.csv")]) == 2
    err = _err(capsys)
    assert str(p) in err and "jumps back" in err and err.count("\n") <= 1 and not (tmp_path / "f.csv").exists()


@pytest.mark.parametrize("value", ["1e300", "-1e300", "1e16"])
def test_times_beyond_the_bound_are_refused(tmp_path, value):
    p = _edit(_csv(tmp_path), 1, 0, value)
    with pytest.raises(FormatError, match="beyond"):
        from fusekin.io import read
        read(p)


def _mcap(tmp_path, origin=None, bone_lengths=np.full(24, 0.3), n=12, name="s.mcap") -> Path:
    rec = _rec(n)
    poses = {"a": RigidTransform(np.eye(3), np.zeros(3))}
    path = write_skeleton_mcap(tmp_path / name, [SensorStream("a", rec.t, rec.t, rec.joints, rec.state)], poses,
                               bone_lengths)
    if origin is not None:                    # rewrite the calibration record's origin
        import io
        import json

        from mcap.reader import make_reader
        from mcap.writer import Writer
        r = make_reader(io.BytesIO(path.read_bytes()))
        s = r.get_summary()
        cal = json.loads(next(iter(r.iter_metadata())).metadata["json"])
        cal["time_origin_s"] = origin
        out = io.BytesIO()
        w = Writer(out)
        w.start()
        sid = {k: w.register_schema(v.name, v.encoding, v.data) for k, v in s.schemas.items()}
        cid = {k: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id], dict(c.metadata))
               for k, c in s.channels.items()}
        w.add_metadata("fusekin.calibration", {"version": "1", "json": json.dumps(cal)})
        for _, c, m in r.iter_messages():
            w.add_message(cid[c.id], m.log_time, m.data, m.publish_time)
        w.finish()
        path.write_bytes(out.getvalue())
    return path


def test_replay_of_a_stream_with_time_origin_1e308_is_refused_not_a_hang(tmp_path, capsys):
    p = _mcap(tmp_path, origin=1e308)
    assert main(["replay", str(p), "--out", str(tmp_path / "r.csv")]) == 2
    assert "time_origin_s 1e+308" in _err(capsys)


@pytest.mark.parametrize("rate", ["1e300", "0", "-3", "nan", "1_000", "３０"])
def test_replay_rate_out_of_bounds_is_an_argument_error(tmp_path, capsys, rate):
    with pytest.raises(SystemExit) as e:
        main(["replay", str(_mcap(tmp_path)), "--out", str(tmp_path / "r.csv"), "--rate", rate])
    assert e.value.code == 2 and "--rate" in capsys.readouterr().err


def test_replay_ticks_are_bounded(tmp_path, monkeypatch):
    from fusekin.realtime import replay_mcap

    monkeypatch.setitem(LIMITS, "max_output_ticks", 100)
    with pytest.raises(FormatError, match="output ticks"):
        replay_mcap(_mcap(tmp_path), rate_hz=1000.0)


def test_mcap_with_zero_frames_or_wrong_bone_lengths(tmp_path, capsys):
    empty = _mcap(tmp_path, n=0)
    assert main(["inspect", str(empty)]) == 0
    capsys.readouterr()
    assert main(["replay", str(empty), "--out", str(tmp_path / "r.csv")]) == 2
    assert "holds no skeleton frame" in _err(capsys)
    assert main(["fuse", str(empty), "--out", str(tmp_path / "r.csv")]) == 2
    assert str(empty) in _err(capsys)
    p = _mcap(tmp_path, bone_lengths=np.full(7, 0.3), name="b.mcap")
    assert main(["replay", str(p), "--out", str(tmp_path / "r.csv")]) == 2
    assert "bone_lengths_m must be 24" in _err(capsys)


# ------------------------------------------------------------------------------------ 3. trial ids

@pytest.mark.parametrize("tid", ["/tmp/evil", "../../evil", "a/b", ".hidden", "x" * 101, "a\\b", "ü"])
def test_a_trial_id_that_is_a_path_is_refused_naming_the_line(tmp_path, tid):
    shutil.copytree(EXAMPLE, tmp_path / "s")
    m = tmp_path / "s" / "session.toml"
    m.write_text(m.read_text().replace('id = "knee_flexion_r_1"', f'id = {tid!r}'.replace("'", '"')
                                       if "\\" not in tid else "id = 'a\\b'"))
    with pytest.raises(FormatError, match="not a safe file name") as e:
        read_session(tmp_path / "s")
    assert e.value.path == str(m) and e.value.line is not None


@pytest.mark.parametrize("edit", [('kind = "kinect_v2"', 'kind = ["kinect_v2"]'),
                                  ('format = "qtm_tsv"', "format = 3"),
                                  ('movement = "knee_flexion"', 'movement = ["knee_flexion"]'),
                                  ('side = "right"', "side = {a = 1}"),
                                  ('reference = "static/qualisys.tsv.gz"', 'reference = "a\\u0000b"'),
                                  ('reference = "static/qualisys.tsv.gz"', f'reference = "{"n" * 300}"')])
def test_manifest_values_of_the_wrong_type_are_one_line(tmp_path, capsys, edit):
    shutil.copytree(EXAMPLE, tmp_path / "s")
    m = tmp_path / "s" / "session.toml"
    assert edit[0] in m.read_text()
    m.write_text(m.read_text().replace(edit[0], edit[1], 1))
    assert main(["inspect", str(tmp_path / "s")]) == 2
    assert str(m) in _err(capsys)


# --------------------------------------------------------------------------------- 4. output paths

def _fuse_to(tmp_path, out) -> int:
    return main(["fuse", str(_csv(tmp_path)), "--out", str(out)])


def test_out_onto_a_device_a_fifo_a_symlink_or_a_folder_is_refused(tmp_path, capsys):
    target = tmp_path / "target.csv"
    target.write_text("precious\n")
    (tmp_path / "link.csv").symlink_to(target)
    os.mkfifo(tmp_path / "fifo.csv")
    (tmp_path / "folder").mkdir()
    for out, what in [("/dev/null", "character device"), (tmp_path / "fifo.csv", "FIFO"),
                      (tmp_path / "link.csv", "symlink"), (tmp_path / "folder", "a folder")]:
        assert _fuse_to(tmp_path, out) == 2
        err = _err(capsys)
        assert str(out) in err and what in err
    assert target.read_text() == "precious\n" and (tmp_path / "fifo.csv").is_fifo()


def test_a_file_where_a_folder_is_expected_is_refused(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert main(["fuse", str(EXAMPLE), "--trial", "all", "--out", str(tmp_path / "f")]) == 2
    assert "expected a folder" in _err(capsys)
    assert main(["simulate", "quick", "-o", str(tmp_path / "f"), "--quiet"]) == 2
    assert "expected a folder" in _err(capsys)
    assert _fuse_to(tmp_path, tmp_path / "f" / "x.csv") == 2
    assert "expected a folder" in _err(capsys)


def test_a_full_disk_is_reported_as_such(tmp_path):
    """A real full disk: a 64 KiB tmpfs (needs mount rights; else skipped)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here (not root?)")
    try:
        (mnt / "old.csv").write_text("previous\n")
        with pytest.raises(OutputError, match="no space left on device"):
            with atomic_output(mnt / "old.csv") as fh:
                fh.write("x" * 200_000)
        assert (mnt / "old.csv").read_text() == "previous\n" and len(list(mnt.iterdir())) == 1
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_dev_full_is_refused_before_writing(tmp_path, capsys):
    assert _fuse_to(tmp_path, "/dev/full") == 2
    assert "character device" in _err(capsys)


# ---------------------------------------------------------------------------- 6. the rest of item 6

def test_a_fifo_or_dangling_symlink_as_input_is_refused_not_a_hang(tmp_path, capsys):
    os.mkfifo(tmp_path / "k.csv")
    assert main(["inspect", str(tmp_path / "k.csv")]) == 2
    assert "not a regular file" in _err(capsys)
    (tmp_path / "d.csv").symlink_to(tmp_path / "gone.csv")
    assert main(["inspect", str(tmp_path / "d.csv")]) == 2
    assert "dangling symlink" in _err(capsys)


def test_a_session_whose_manifest_is_a_dangling_symlink_is_not_zero_recordings(tmp_path, capsys):
    (tmp_path / "session.toml").symlink_to(tmp_path / "nowhere.toml")
    assert main(["inspect", str(tmp_path)]) == 2
    assert "session.toml: dangling symlink" in _err(capsys)


def test_unreadable_folder_entries_are_passed_over(tmp_path, capsys):
    """Root reads through chmod, so the unreadable entries are a loop of symlinks (ELOOP when followed)
    and a FIFO (reading it would block): the folder's one regular file is summarised, nothing hangs."""
    _csv(tmp_path)
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    os.mkfifo(tmp_path / "fifo.csv")
    assert main(["inspect", str(tmp_path), "--json"]) == 0
    import json
    out = json.loads(capsys.readouterr().out)
    assert [Path(f["path"]).name for f in out["files"]] == ["k.csv"]     # the FIFO and the loop not read


@pytest.mark.parametrize("text", ["1_000", "１", "٣", "0x1F"])
def test_numbers_only_in_ascii_digits(tmp_path, text):
    p = _edit(_csv(tmp_path), 2, 1, text)
    with pytest.raises(FormatError, match=r"k.csv:3: column 'SpineBase_x' is not a number"):
        read_kinect_csv(p)


def test_one_implausible_coordinate_is_missing_with_a_warning_and_inspect_says_so(tmp_path, capsys):
    p = _edit(_csv(tmp_path), 5, 1, "1e308")
    with pytest.warns(FormatWarning, match=r"k.csv: 1 sample\(s\) with a coordinate beyond 1000 m .* line 6"):
        rec = read_kinect_csv(p)
    assert np.isnan(rec.joints[4, 0]).all() and rec.state[4, 0] == 0 and np.isfinite(rec.joints[3]).all()
    assert main(["inspect", str(p)]) == 0
    assert "beyond 1000 m" in capsys.readouterr().out


@pytest.mark.parametrize("value", ["1e200", "0"])
def test_single_recording_fuse_survives_a_huge_field_and_all_zero_coordinates(tmp_path, capsys, value):
    p = _csv(tmp_path)
    if value == "0":
        lines = p.read_text().splitlines()
        p.write_text("\n".join([lines[0]] + [",".join(f if k == 0 or k % 4 == 0 else "0" for k, f in
                                                      enumerate(ln.split(","))) for ln in lines[1:]]) + "\n")
    else:
        _edit(p, 3, 5, value)
    rc = main(["fuse", str(p), "--out", str(tmp_path / "f.csv")])
    err = _err(capsys)
    if value == "0":                    # at the camera's origin no joint is measurable: refused
        assert rc == 2 and "nothing to filter" in err and str(p) in err
    else:                               # the huge field is one missing sample; the rest is filtered
        assert rc == 0 and (tmp_path / "f.csv").exists()


@pytest.mark.parametrize("args, what", [(["--subjects", "0"], "--subjects"), (["--subjects", "-3"], "--subjects"),
                                        (["--seed", "-1"], "--seed"), (["--jobs", "0"], "--jobs")])
def test_simulate_counts_are_bounded(tmp_path, capsys, args, what):
    with pytest.raises(SystemExit) as e:
        main(["simulate", "quick", "-o", str(tmp_path / "o"), *args])
    assert e.value.code == 2 and what in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_warnings_are_one_line_without_the_source_line(tmp_path):
    p = _edit(_csv(tmp_path), 5, 1, "1e308")
    done = subprocess.run([sys.executable, "-m", "fusekin.cli", "fuse", str(p), "--out", str(tmp_path / "f.csv")],
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO / "src")})
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 0 and lines and all(ln.startswith("fusekin: warning: ") for ln in lines), done.stderr


def _default_sigint() -> None:
    """In the child: Ctrl-C as a terminal delivers it. A suite started in the background of a
    non-interactive shell inherits SIGINT ignored, and Python then never raises KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _started(proc) -> None:
    """Wait until the CLI has loaded numpy (its handler is installed before that)."""
    for _ in range(2000):
        try:
            if "numpy" in Path(f"/proc/{proc.pid}/maps").read_text():
                return
        except OSError:
            break
        time.sleep(0.005)


def test_ctrl_c_during_start_up_is_one_line_and_130():
    if not Path("/proc/self/maps").exists():
        pytest.skip("needs /proc to see the start-up")
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    for delay in (0.0, 0.3):
        p = subprocess.Popen([sys.executable, "-m", "fusekin.cli", "inspect", str(EXAMPLE)], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint)
        _started(p)
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
        assert p.returncode in (130, 0) and err.count("\n") <= 1 and "Traceback" not in err, err


def test_ctrl_c_with_jobs_2_stops_the_workers(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    for k in (1, 2):
        shutil.copytree(EXAMPLE, tmp_path / f"S{k}")
    p = subprocess.Popen([sys.executable, "-m", "fusekin.cli", "validate", str(tmp_path / "S1"), str(tmp_path / "S2"),
                          "--out", str(tmp_path / "o"), "--jobs", "2"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True, preexec_fn=_default_sigint)
    deadline = time.time() + 60
    while time.time() < deadline and len(_children(p.pid)) < 2:
        time.sleep(0.05)
    kids = _children(p.pid)
    os.killpg(p.pid, signal.SIGINT)               # as a terminal's Ctrl-C: the whole process group
    _, err = p.communicate(timeout=60)
    time.sleep(0.5)
    assert p.returncode == 130 and err.strip().splitlines()[-1] == "fusekin: interrupted", err
    assert "Traceback" not in err and not [k for k in kids if Path(f"/proc/{k}").exists()
                                           and "zombie" not in _status(k)]
    assert (tmp_path / "o" / "INCOMPLETE").exists()


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _status(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/status").read_text().lower()
    except OSError:
        return "zombie"


def test_an_interrupted_validate_leaves_a_marker(tmp_path, monkeypatch):
    from fusekin import validate as v

    def boom(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(v, "_validate_sessions", boom)
    with pytest.raises(KeyboardInterrupt):
        v.validate_cohort([EXAMPLE], tmp_path / "out")
    assert "has not finished" in (tmp_path / "out" / v.INCOMPLETE_MARKER).read_text()


def test_ctrl_c_during_simulate_with_jobs_2_stops_the_workers(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    p = subprocess.Popen([sys.executable, "-m", "fusekin.cli", "simulate", "default", "-o", str(tmp_path / "c"),
                          "--subjects", "4", "--jobs", "2"], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=_default_sigint)
    deadline = time.time() + 60
    while time.time() < deadline and len(_children(p.pid)) < 2:
        time.sleep(0.05)
    kids = _children(p.pid)
    time.sleep(0.5)                               # the workers are simulating, not starting
    os.killpg(p.pid, signal.SIGINT)
    t0 = time.time()
    _, err = p.communicate(timeout=60)
    stopped_s = time.time() - t0
    time.sleep(0.5)
    # stopped at once, not after the workers finished their subjects (a default subject takes ~10 s)
    assert stopped_s < 5.0, f"took {stopped_s:.1f} s to stop"
    assert p.returncode == 130 and err.strip().splitlines()[-1] == "fusekin: interrupted", err
    assert "Traceback" not in err and not [k for k in kids if Path(f"/proc/{k}").exists()
                                           and "zombie" not in _status(k)]
