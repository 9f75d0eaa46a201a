"""The real-time mode: MCAP skeleton streams (written and read by the real mcap library), the online
fuser, and its replay against the offline filter."""
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.writer import Writer

from fusekin import FormatError
from fusekin.cli import main
from fusekin.fusion.engine import fuse_streams
from fusekin.io.mcap import (
    CALIBRATION_RECORD,
    SensorStream,
    iter_skeleton_messages,
    open_skeleton_mcap,
    write_skeleton_mcap,
)
from fusekin.io.outputs import read_table
from fusekin.io.session import read_session
from fusekin.pipeline import SessionRun
from fusekin.realtime import OnlineFuser, export_trial_mcap, replay, replay_mcap
from fusekin.simulate.cohort import simulate_cohort
from fusekin.skeleton import FLAG_PREDICTED, stack_frames
from test_ukf import bone_lengths, make_streams


def synthetic_mcap(path, duration=2.0, seed=0, nan_joint=None):
    streams = make_streams(duration=duration, seed=seed)
    sensors = []
    for name, t, z, state, pose in streams:
        z = z.copy()
        state = state.copy()
        if nan_joint is not None:
            z[5:9, nan_joint] = np.nan
            state[5:9, nan_joint] = 0
        state[10:12, 3] = 1                                # a few Inferred samples
        sensors.append(SensorStream(name, t + 100.25, t * 1.0001 + 7.0, z, state))
    poses = {s[0]: s[4] for s in streams}
    write_skeleton_mcap(path, sensors, poses, bone_lengths(), source="synthetic")
    return sensors, poses


def offline_filter(path, t_out):
    """fuse_streams (filter only) on the frames as read back from the file."""
    header = open_skeleton_mcap(path)
    msgs = list(iter_skeleton_messages(path, header))
    streams = []
    for k in header.sensors:
        m = [x for x in msgs if x.sensor == k]
        streams.append((k, np.array([x.t for x in m]), np.array([x.joints for x in m]),
                        np.array([x.state for x in m]), header.poses[k]))
    return fuse_streams(streams, t_out, header.bone_lengths, smooth=False)


# ------------------------------------------------------------------------------------------- MCAP

def test_mcap_round_trip_keeps_frames_states_nans_and_calibration(tmp_path):
    p = tmp_path / "s.mcap"
    sensors, poses = synthetic_mcap(p, nan_joint=7)
    h = open_skeleton_mcap(p)
    assert h.sensors == ("k0", "k1") and h.space == "lab" and h.source == "synthetic"
    assert h.n_messages == sum(len(s.t) for s in sensors)
    for k, pose in poses.items():
        np.testing.assert_array_equal(h.poses[k].R, pose.R)
        np.testing.assert_array_equal(h.poses[k].t, pose.t)
    np.testing.assert_array_equal(h.bone_lengths, bone_lengths())
    msgs = list(iter_skeleton_messages(p))
    times = [m.t for m in msgs]
    assert times == sorted(times)                          # one stream, in log-time order
    for s in sensors:
        m = [x for x in msgs if x.sensor == s.name]
        assert len(m) == len(s.t)
        np.testing.assert_allclose([x.t for x in m], s.t, atol=1e-9, rtol=0)   # nanosecond log times
        np.testing.assert_array_equal([x.device_time_s for x in m], s.device_time_s)
        np.testing.assert_array_equal(np.array([x.joints for x in m]), s.joints)   # NaN where NaN
        np.testing.assert_array_equal(np.array([x.state for x in m]), s.state)


def test_mcap_messages_are_json_with_a_json_schema_any_tool_can_read(tmp_path):
    from mcap.reader import make_reader
    p = tmp_path / "s.mcap"
    synthetic_mcap(p, duration=0.2)
    with open(p, "rb") as fh:
        r = make_reader(fh)
        schema, channel, message = next(r.iter_messages())
        assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
        assert channel.topic == "/kinect/k0/skeleton"
        doc = json.loads(message.data)
        assert set(doc) == {"device_time_s", "joints", "state"} and len(doc["joints"]) == 25
        assert json.loads(schema.data)["required"] == ["device_time_s", "joints", "state"]
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        assert json.loads(meta[CALIBRATION_RECORD]["json"])["sensors"].keys() == {"k0", "k1"}


def test_writer_refuses_bad_streams(tmp_path):
    (_, t, z, state, pose), = make_streams(duration=0.5)[:1]
    with pytest.raises(ValueError, match="no pose"):
        write_skeleton_mcap(tmp_path / "a.mcap", [SensorStream("k0", t, t, z, state)], {})
    with pytest.raises(ValueError, match="non-decreasing"):
        write_skeleton_mcap(tmp_path / "a.mcap", [SensorStream("k0", t[::-1], t, z, state)], {"k0": pose})
    with pytest.raises(ValueError, match="25, 3"):
        write_skeleton_mcap(tmp_path / "a.mcap", [SensorStream("k0", t, t, z[:, :3], state)], {"k0": pose})
    assert not (tmp_path / "a.mcap").exists()


def test_bad_files_raise_format_error_naming_the_file_and_leave_it_unchanged(tmp_path):
    text = tmp_path / "not.mcap"
    text.write_text("time_s,SpineBase_x\n")
    with pytest.raises(FormatError, match="not.mcap"):
        open_skeleton_mcap(text)

    good = tmp_path / "good.mcap"
    synthetic_mcap(good, duration=1.0)
    data = good.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])                # truncated mid-file: no summary, broken chunk
    digest = hashlib.sha256(cut.read_bytes()).hexdigest()
    with pytest.raises(FormatError, match="cut.mcap"):
        list(iter_skeleton_messages(cut))
    assert hashlib.sha256(cut.read_bytes()).hexdigest() == digest

    plain = tmp_path / "plain.mcap"                        # an MCAP file, but not a fusekin stream
    with open(plain, "wb") as fh:
        w = Writer(fh)
        w.start()
        w.finish()
    with pytest.raises(FormatError, match="fusekin.calibration"):
        open_skeleton_mcap(plain)

    # a message that breaks the schema (24 joints)
    with open(tmp_path / "bad2.mcap", "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("fusekin.KinectSkeleton", "jsonschema", b"{}")
        cid = w.register_channel("/kinect/k0/skeleton", "json", sid, {"sensor": "k0"})
        w.add_metadata(CALIBRATION_RECORD, {"version": "1", "json": json.dumps(
            {"space": "lab", "time_origin_s": 0.0, "sensors": {"k0": {"R": np.eye(3).tolist(), "t": [0, 0, 0]}},
             "bone_lengths_m": None})})
        w.add_message(cid, 1000, json.dumps({"device_time_s": 0.0, "joints": [[0, 0, 1]] * 24,
                                             "state": [2] * 25}).encode(), 1000)
        w.finish()
    with pytest.raises(FormatError, match=r"message 0 on /kinect/k0/skeleton.*25 joints"):
        list(iter_skeleton_messages(tmp_path / "bad2.mcap"))

    flat_pose = {"k0": {"R": [[1, 0], [0, 1]], "t": [0, 0, 0]}}
    for cal, why in [({"space": "lab", "time_origin_s": 0.0, "sensors": flat_pose}, "finite 3x3"),
                     ({"space": "lab", "sensors": {}}, "missing or malformed"),
                     ("not json", "bad JSON")]:
        p = tmp_path / "badcal.mcap"
        with open(p, "wb") as fh:
            w = Writer(fh)
            w.start()
            text = cal if isinstance(cal, str) else json.dumps(cal)
            w.add_metadata(CALIBRATION_RECORD, {"version": "1", "json": text})
            w.finish()
        with pytest.raises(FormatError, match=why):
            open_skeleton_mcap(p)


@pytest.fixture(scope="module")
def good_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("mc") / "good.mcap"
    synthetic_mcap(p, duration=0.3)
    return p


@settings(max_examples=150)
@given(data=st.data())
def test_mangled_mcap_gives_format_error_or_frames_never_another_exception(good_file, tmp_path_factory, data):
    raw = bytearray(good_file.read_bytes())
    cut = data.draw(st.integers(0, len(raw)))
    flips = data.draw(st.lists(st.tuples(st.integers(0, len(raw) - 1), st.integers(0, 255)), max_size=6))
    for i, v in flips:
        raw[i] = v
    p = tmp_path_factory.mktemp("mangled") / "m.mcap"
    p.write_bytes(bytes(raw[:cut]) if data.draw(st.booleans()) else bytes(raw))
    try:
        for m in iter_skeleton_messages(p):
            assert m.joints.shape == (25, 3) and m.state.shape == (25,)
    except FormatError as exc:
        assert "m.mcap" in str(exc)


def test_inspect_and_read_know_mcap_streams(tmp_path, capsys):
    from fusekin.io import read, sniff_format
    from fusekin.summary import summarize_path
    p = tmp_path / "two.mcap"
    sensors, _ = synthetic_mcap(p, duration=0.5)
    assert sniff_format(p) == "mcap"
    s = summarize_path(p)
    assert s["kind"] == "file" and s["sensors"] == ["k0", "k1"]
    assert [x["frames"] for x in s["streams"]] == [len(x.t) for x in sensors]
    assert s["streams"][0]["clock_start_s"] == pytest.approx(sensors[0].device_time_s[0])   # the sensor's clock
    assert s["streams"][0]["states"]["head"]["inferred"] > 0                               # the Inferred samples
    assert main(["inspect", str(p)]) == 0
    assert "[k1]" in capsys.readouterr().out
    with pytest.raises(FormatError, match="holds 2 sensors"):
        read(p)
    one = tmp_path / "one.mcap"
    (_, t, z, state, pose), = make_streams(duration=0.5)[:1]
    write_skeleton_mcap(one, [SensorStream("k0", t, t + 3.0, z, state)], {"k0": pose})
    rec = read(one)
    np.testing.assert_array_equal(rec.joints, z)
    np.testing.assert_array_equal(rec.t, t + 3.0)
    np.testing.assert_allclose(rec.meta["stream_t"], t, atol=1e-9, rtol=0)


# ------------------------------------------------------------------------------- online fusion

def test_replay_is_the_offline_filter_to_the_bit(tmp_path):
    p = tmp_path / "s.mcap"
    synthetic_mcap(p, duration=3.0, nan_joint=11)
    r = replay_mcap(p)
    assert len(r.skeleton.t) == pytest.approx(3.0 * 30, abs=2)
    np.testing.assert_allclose(np.diff(r.skeleton.t), 1 / 30, rtol=1e-9)
    off = offline_filter(p, r.skeleton.t)
    np.testing.assert_array_equal(r.skeleton.joints, off.joints)
    np.testing.assert_array_equal(r.skeleton.cov, off.cov)
    np.testing.assert_array_equal(r.skeleton.sd, off.sd)
    np.testing.assert_array_equal(r.skeleton.flags, off.flags)
    assert np.isfinite(r.skeleton.joints).all()
    s = r.latency_summary()
    assert s["frames"] == open_skeleton_mcap(p).n_messages and s["outputs"] == len(r.skeleton.t)
    assert s["median_us"] > 0 and s["realtime_factor"] > 0


def test_online_fuser_ticks_emission_rules():
    (name0, t0, z0, st0, pose0), (name1, t1, z1, st1, pose1) = make_streams(duration=1.0)
    f = OnlineFuser(["k0", "k1"], {"k0": pose0, "k1": pose1}, bone_lengths(), rate_hz=30.0)
    blank = np.full((25, 3), np.nan)
    assert f.push(0.0, "k0", blank, np.zeros(25)) == []    # nothing usable: no estimate, no output
    assert f.state is None
    assert f.push(t0[0], "k0", z0[0], st0[0]) == []       # initialises; the first tick is at its time
    out = f.push(t0[0], "k1", z1[0], st1[0])              # a frame at the tick's time comes before it
    assert out == []
    out = f.push(t0[0] + 0.05, "k0", z0[1], st0[1])       # passes the ticks at +0 and +1/30
    assert [o.t for o in out] == pytest.approx([t0[0], t0[0] + 1 / 30])
    assert out[0].flags == 0 and out[1].flags == FLAG_PREDICTED   # nothing arrived in (t0, t0 + 1/30]
    late_before = f.late
    f.push(t0[0] + 0.01, "k1", z1[1], st1[1])             # older than the state: applied late
    assert f.late == late_before + 1
    rest = f.flush(t0[0] + 0.2)
    assert rest[-1].t <= t0[0] + 0.2 + 1e-9 and len(rest) == 5
    assert all(np.isfinite(o.joints).all() and (o.sd > 0).all() for o in rest)
    with pytest.raises(ValueError, match="rate_hz"):
        OnlineFuser(["k0"], {"k0": pose0}, rate_hz=0)


def test_paced_replay_takes_at_least_the_stream_time_over_the_speed(tmp_path):
    p = tmp_path / "s.mcap"
    synthetic_mcap(p, duration=0.5)
    r = replay_mcap(p, speed=10.0)
    assert r.wall_s >= r.stream_s / 10.0 and r.behind_s >= 0.0


# ------------------------------------------------------------------------------ sessions, CLI

@pytest.fixture(scope="module")
def session_root(tmp_path_factory):
    return simulate_cohort("quick", tmp_path_factory.mktemp("rt"), subjects=1)[0]


def test_export_a_session_trial_and_replay_it(session_root, tmp_path):
    s = read_session(session_root)
    run = SessionRun(s)
    trial = s.trials[0]
    # without the session's own estimates, the replay is the plain filter, to the bit
    p = export_trial_mcap(run, trial, tmp_path / "trial.mcap", self_calibration=False)
    h = open_skeleton_mcap(p)
    assert h.self_calibration == {}
    assert set(h.sensors) == set(s.kinects) and trial.id in h.source
    for k in h.sensors:
        np.testing.assert_array_equal(h.poses[k].R, run.alignment.poses[k].R)
    np.testing.assert_array_equal(h.bone_lengths, run.bone_lengths)
    r = replay_mcap(p)
    off = offline_filter(p, r.skeleton.t)
    np.testing.assert_array_equal(r.skeleton.joints, off.joints)
    # the stream is the pipeline's input: its frames are the corrected recordings on the reference clock
    msgs = [m for m in iter_skeleton_messages(p) if m.sensor == h.sensors[0]]
    k = h.sensors[0]
    rec = run.alignment.corrected(k, run.recs(trial)[k])
    np.testing.assert_array_equal(np.array([m.joints for m in msgs]), rec.joints)
    np.testing.assert_allclose([m.t for m in msgs], run.alignment.clocks[(trial.id, k)].to_reference(rec.t),
                               atol=1e-9, rtol=0)


def test_a_raw_stream_is_corrected_online_as_the_pipeline_corrects_it(session_root, tmp_path):
    s = read_session(session_root)
    run = SessionRun(s)
    trial = s.trials[1]
    corrected = export_trial_mcap(run, trial, tmp_path / "c.mcap")
    raw = export_trial_mcap(run, trial, tmp_path / "r.mcap", corrected=False)
    assert open_skeleton_mcap(corrected).joint_offsets == {}
    h = open_skeleton_mcap(raw)
    assert set(h.joint_offsets) == set(run.alignment.offsets) and "calibration in this record" in h.source
    k = h.sensors[0]
    np.testing.assert_array_equal(np.array([m.joints for m in iter_skeleton_messages(raw) if m.sensor == k]),
                                  run.recs(trial)[k].joints)            # the frames as the sensor gave them
    a, b = replay_mcap(corrected), replay_mcap(raw)
    np.testing.assert_array_equal(a.skeleton.t, b.skeleton.t)
    np.testing.assert_allclose(b.skeleton.joints, a.skeleton.joints, atol=1e-9, rtol=0)
    np.testing.assert_allclose(b.skeleton.sd, a.skeleton.sd, atol=1e-9, rtol=0)
    # and the correction matters: the same raw frames fused without it are centimetres away
    from fusekin.realtime import OnlineFuser
    plain = replay(iter_skeleton_messages(raw, h), OnlineFuser(h.sensors, h.poses, h.bone_lengths))
    assert np.abs(plain.skeleton.joints - a.skeleton.joints).max() > 0.01


def test_malformed_joint_offsets_are_a_format_error(tmp_path):
    p = tmp_path / "s.mcap"
    (_, t, z, state, pose), = make_streams(duration=0.2)[:1]
    write_skeleton_mcap(p, [SensorStream("k0", t, t, z, state)], {"k0": pose}, joint_offsets={"k0": {"offset": [1]}})
    with pytest.raises(FormatError, match="malformed joint_offsets"):
        replay_mcap(p)
    write_skeleton_mcap(p, [SensorStream("k0", t, t, z, state)], {"k0": pose}, joint_offsets={"k9": {}})
    with pytest.raises(FormatError, match="joint_offsets must map sensors"):
        open_skeleton_mcap(p)


def test_cli_export_and_replay(session_root, tmp_path, capsys):
    s = read_session(session_root)
    trial = s.trials[0].id
    mc = tmp_path / "t.mcap"
    assert main(["export-mcap", str(session_root), "--trial", trial, "--out", str(mc)]) == 0
    out = tmp_path / "fused.csv"
    assert main(["replay", str(mc), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "per frame" in printed and str(out) in printed
    header, table = read_table(out)
    assert header[0] == "time_s" and header[-1] == "ThumbRight_sd" and table.shape[1] == 101
    assert np.isfinite(table).all()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n garbage")
    assert main(["replay", str(bad), "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.mcap" in err[0]
    assert not (tmp_path / "x.csv").exists()
    assert Path(mc).exists()
    for flag in ("--speed", "--rate"):
        with pytest.raises(SystemExit) as exc:                 # argparse: usage and exit status 2
            main(["replay", str(mc), "--out", str(tmp_path / "x.csv"), flag, "0"])
        assert exc.value.code == 2
    assert "must be between 0.001 and" in capsys.readouterr().err


def test_the_replay_uses_the_sessions_own_estimates(session_root, tmp_path):
    s = read_session(session_root)
    run = SessionRun(s)
    trial = s.trials[1]
    p = export_trial_mcap(run, trial, tmp_path / "est.mcap")
    h = open_skeleton_mcap(p)
    info = run.combined(trial, "ukf").info
    assert h.self_calibration["systematic"] is True
    for i, k in enumerate(info["sensor_names"]):
        np.testing.assert_allclose(h.self_calibration["sd_scale"][k], info["sd_scale"][i])
    with_est = replay_mcap(p).skeleton
    plain = replay_mcap(export_trial_mcap(run, trial, tmp_path / "plain.mcap", self_calibration=False)).skeleton
    assert with_est.joints.shape == plain.joints.shape and not np.array_equal(with_est.joints, plain.joints)


def test_online_systematic_estimate_removes_opposite_biases():
    from test_systematic import biased_streams
    from test_ukf import look_pose, skeleton
    from fusekin.fusion.systematic import load_systematic_model
    near, far = look_pose([1.8, 1.0, 1.0]), look_pose([3.4, -1.9, 1.0])
    bias = np.array([0.03, -0.02, 0.015])
    streams = biased_streams([bias, -bias], poses=(near, far))
    poses = {sm.name: sm.pose for sm in streams}
    msgs = sorted((t, sm.name, z, q) for sm in streams for t, z, q in zip(sm.t_ref, sm.joints, sm.state))

    def run(systematic):
        f = OnlineFuser([sm.name for sm in streams], poses, systematic=systematic)
        out = [o for t, k, z, q in msgs for o in f.push(t, k, z, q)]
        sk = stack_frames(out, {})
        late = sk.t > 3.0                       # after the estimate has had its window
        return np.sqrt(np.mean(np.sum((sk.joints[late] - skeleton(sk.t[late])) ** 2, axis=-1)))

    plain, est = run(None), run(load_systematic_model())
    assert plain > 0.012 and est < 0.6 * plain


@pytest.mark.parametrize("scale,ok", [([1.0] * 25, True), ([1.0] * 24, False), ([0.0] * 25, False)],
                         ids=["good", "short", "zero"])
def test_self_calibration_record_round_trips_and_bad_values_are_refused(tmp_path, scale, ok):
    sensors, poses = synthetic_mcap(tmp_path / "s.mcap", duration=0.3)
    p = tmp_path / "sc.mcap"
    write_skeleton_mcap(p, sensors, poses, bone_lengths(),
                        self_calibration={"systematic": True, "sd_scale": {sensors[0].name: scale}})
    if ok:
        h = open_skeleton_mcap(p)
        assert h.self_calibration["systematic"] is True
        np.testing.assert_array_equal(h.self_calibration["sd_scale"][sensors[0].name], scale)
    else:
        with pytest.raises(FormatError, match="sc.mcap.*sd_scale"):
            open_skeleton_mcap(p)
