"""Kinect skeleton streams in MCAP files: what the real-time mode replays (:mod:`fusekin.realtime`).

MCAP (https://mcap.dev) is a container of timestamped messages on named channels; the ``mcap`` library
writes and reads it. fusekin's layout (an extension of the data contract, documented in docs/formats.md sec. 5):

* one channel per Kinect, topic ``/kinect/<sensor>/skeleton``, message encoding ``json``, schema
  ``fusekin.KinectSkeleton`` (JSON Schema, :data:`SKELETON_SCHEMA`): per frame the sensor's own stamp
  ``device_time_s`` (FORMATS sec. 2a ``time_s``), the 25 camera-space ``joints`` (metres, FORMATS sec. 1;
  ``null`` for a missing coordinate) and the 25 ``state`` values (TrackingState);
* the message ``log_time`` is the frame's time on the stream's common clock (for a session export: the
  trial's reference clock, through the session's clock alignment), in nanoseconds after
  ``time_origin_s``; ``publish_time`` is the same; ``sequence`` counts the channel's frames;
* one metadata record ``fusekin.calibration`` with the keys ``version`` (``"1"``) and ``json``: the
  sensors' poses (``p_lab = R @ p_cam + t``), the static-trial bone lengths (or null), the space the
  poses lead to (``"lab"`` or a sensor's camera space), ``time_origin_s``, the source, and optionally
  ``joint_offsets``: per sensor the joint-offset calibration still to be removed from its frames
  (:func:`fusekin.align.offsets.offsets_to_dict`; absent when the frames are already corrected), and
  optionally ``self_calibration``: the session's own estimates for the online fuser,
  ``{"systematic": true|false, "sd_scale": {sensor: 25 numbers}}`` (:mod:`fusekin.fusion.selfcal`).

JSON keeps the files readable by any MCAP tool (Foxglove shows them as they are); a frame is about
1.3 kB before the chunk compression (zstd).
"""
from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fusekin.errors import FormatError
from fusekin.geometry import RigidTransform
from fusekin.io.common import LIMITS, check_input_file, check_times, implausible_as_missing
from fusekin.io.output_paths import atomic_output
from fusekin.models import kinect_model

SCHEMA_NAME = "fusekin.KinectSkeleton"
CALIBRATION_RECORD = "fusekin.calibration"
TOPIC_PREFIX = "/kinect/"
TOPIC_SUFFIX = "/skeleton"
N_JOINTS = 25

#: JSON Schema of one skeleton message.
SKELETON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCHEMA_NAME,
    "description": "One Kinect v2 body frame (fusekin; FORMATS.md sec. 1-2: camera space, metres, "
                   "JointType order, TrackingState 0 NotTracked / 1 Inferred / 2 Tracked)",
    "type": "object",
    "properties": {
        "device_time_s": {"type": "number", "description": "stamp on the sensor's own clock, s"},
        "joints": {"type": "array", "minItems": N_JOINTS, "maxItems": N_JOINTS,
                   "items": {"type": "array", "minItems": 3, "maxItems": 3,
                             "items": {"type": ["number", "null"]}},
                   "description": "camera-space x, y, z per joint, m (null: missing)"},
        "state": {"type": "array", "minItems": N_JOINTS, "maxItems": N_JOINTS,
                  "items": {"type": "integer", "minimum": 0, "maximum": 2}},
    },
    "required": ["device_time_s", "joints", "state"],
}


class SensorStream(NamedTuple):
    """One sensor's frames for :func:`write_skeleton_mcap`.

    ``t`` (N,) on the common clock, s (finite, non-decreasing); ``device_time_s`` (N,) the sensor's own
    stamps; ``joints`` (N, 25, 3) camera space, m (NaN allowed); ``state`` (N, 25) TrackingState.
    """

    name: str
    t: np.ndarray
    device_time_s: np.ndarray
    joints: np.ndarray
    state: np.ndarray


class SkeletonMessage(NamedTuple):
    """One frame read back: ``t`` on the common clock (s), the sensor's name, its own stamp
    ``device_time_s``, ``joints`` (25, 3) camera space m (NaN where null), ``state`` (25,) int8."""

    t: float
    sensor: str
    device_time_s: float
    joints: np.ndarray
    state: np.ndarray


@dataclass(frozen=True)
class SkeletonFile:
    """What :func:`open_skeleton_mcap` finds in a file besides the messages.

    Attributes
    ----------
    path : Path
    sensors : tuple of str
        In channel order.
    poses : dict
        ``sensor -> fusekin.geometry.RigidTransform``, ``p_lab = R @ p_cam + t`` (m).
    bone_lengths : ndarray, shape (24,) or None
        Static-trial Kinect bone lengths (``models/kinect_v2.toml`` order), m.
    space : str
        What the poses map into: ``"lab"`` or ``"<sensor> camera"``.
    time_origin_s : float
        Common-clock time of log time 0.
    source : str
        Free text: where the stream came from.
    n_messages : int
        Skeleton messages in the file (from its summary; -1 if it has none).
    joint_offsets : dict
        ``sensor -> dict`` of the calibration record's ``joint_offsets`` (plain lists; empty if none).
    self_calibration : dict
        ``{"systematic": bool, "sd_scale": {sensor: ndarray (25,)}}`` from the record (empty if none).
    """

    path: Path
    sensors: tuple
    poses: dict
    bone_lengths: np.ndarray | None
    space: str
    time_origin_s: float
    source: str
    n_messages: int
    joint_offsets: dict
    self_calibration: dict = None


def _nulls(x):
    """Nested lists and dicts with every non-finite float as None: JSON has no NaN (readers turn null
    back into NaN with ``np.array(..., float)``)."""
    if isinstance(x, dict):
        return {k: _nulls(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_nulls(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _frame_json(device_time: float, joints: np.ndarray, state: np.ndarray) -> bytes:
    return json.dumps({"device_time_s": device_time, "joints": _nulls(joints.tolist()), "state": state.tolist()},
                      separators=(",", ":"), allow_nan=False).encode()


def write_skeleton_mcap(path, streams, poses: dict, bone_lengths=None, space: str = "lab",
                        source: str = "", joint_offsets: dict | None = None,
                        self_calibration: dict | None = None) -> Path:
    """Write Kinect streams as one MCAP file (the layout of the module docstring), atomically.

    Parameters
    ----------
    path : str or Path
    streams : sequence of SensorStream
    poses : dict
        ``sensor -> fusekin.geometry.RigidTransform`` for every stream's sensor.
    bone_lengths : array_like, shape (24,), optional
    space : str
        ``"lab"`` or ``"<sensor> camera"``.
    source : str
        Written into the calibration record.
    joint_offsets : dict, optional
        ``sensor -> dict`` of nested lists (:func:`fusekin.align.offsets.offsets_to_dict`; NaN written as
        null) of calibrations the reader should still apply to the frames.
    self_calibration : dict, optional
        ``{"systematic": bool, "sd_scale": {sensor: (25,)}}``: the session's estimates for the online
        fuser (:class:`fusekin.realtime.OnlineFuser`).

    Returns
    -------
    Path

    Raises
    ------
    ValueError
        Malformed shapes, non-finite or decreasing times, a sensor without a pose.
    """
    from mcap.writer import Writer

    streams = [SensorStream(*s) for s in streams]
    times = []
    for s in streams:
        n = len(s.t)
        if np.shape(s.joints) != (n, N_JOINTS, 3) or np.shape(s.state) != (n, N_JOINTS) or len(s.device_time_s) != n:
            raise ValueError(f"stream {s.name}: joints must be ({n}, 25, 3), state ({n}, 25), "
                             f"device_time_s ({n},)")
        t = np.asarray(s.t, float)
        if not np.isfinite(t).all() or (np.diff(t) < 0).any():
            raise ValueError(f"stream {s.name}: times must be finite and non-decreasing")
        if s.name not in poses:
            raise ValueError(f"stream {s.name}: no pose given")
        times.append(t)
    t_all = np.concatenate(times) if times else np.zeros(0)
    origin = float(np.floor(t_all.min())) if t_all.size else 0.0
    cal = {
        "space": space, "time_origin_s": origin, "source": source,
        "sensors": {s.name: {"R": np.asarray(poses[s.name].R, float).tolist(),
                             "t": np.asarray(poses[s.name].t, float).tolist()} for s in streams},
        "bone_lengths_m": None if bone_lengths is None else np.asarray(bone_lengths, float).tolist(),
    }
    if joint_offsets:
        cal["joint_offsets"] = joint_offsets
    if self_calibration:
        cal["self_calibration"] = _self_calibration_record(self_calibration)
    # messages of all channels in log-time order (stable: at equal times the stream order), as a
    # recorder would have written them
    chan = np.concatenate([np.full(len(t), i) for i, t in enumerate(times)]) if times else np.zeros(0, int)
    row = np.concatenate([np.arange(len(t)) for t in times]) if times else np.zeros(0, int)
    order = np.argsort(t_all, kind="stable")
    log_ns = np.round((t_all - origin) * 1e9).astype(np.int64)
    with atomic_output(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="fusekin")
        schema = w.register_schema(SCHEMA_NAME, "jsonschema", json.dumps(SKELETON_SCHEMA).encode())
        ids = [w.register_channel(f"{TOPIC_PREFIX}{s.name}{TOPIC_SUFFIX}", "json", schema, {"sensor": s.name})
               for s in streams]
        w.add_metadata(CALIBRATION_RECORD, {"version": "1", "json": json.dumps(_nulls(cal), allow_nan=False)})
        for k in order.tolist():
            s, r = streams[chan[k]], int(row[k])
            w.add_message(ids[chan[k]], int(log_ns[k]), _frame_json(float(s.device_time_s[r]),
                          np.asarray(s.joints[r], float), np.asarray(s.state[r]).astype(int)),
                          int(log_ns[k]), sequence=r)
        w.finish()
    return Path(path)


def _reader(fh, path):
    from mcap.reader import make_reader

    try:
        return make_reader(fh)
    except _mcap_errors() as exc:
        raise FormatError(path, f"not a readable MCAP file ({exc})") from None


def _mcap_errors():
    import struct

    from mcap.exceptions import McapError
    try:
        from zstandard import ZstdError         # installed with mcap, which reads zstd chunks with it
    except ImportError:  # pragma: no cover
        ZstdError = McapError
    # what a damaged file raises from the library and its decompressors: a short file makes the seeking
    # reader seek before the start (OSError), a damaged chunk fails in zstd (ZstdError) or lz4
    # (RuntimeError), a damaged length field overflows (OverflowError) or asks for too much (MemoryError)
    return (McapError, struct.error, ValueError, EOFError, KeyError, TypeError, UnicodeDecodeError, OSError,
            ZstdError, RuntimeError, OverflowError, MemoryError, IndexError)


def _calibration(path, reader) -> dict:
    records = [m for m in reader.iter_metadata() if m.name == CALIBRATION_RECORD]
    if not records:
        raise FormatError(path, f"no {CALIBRATION_RECORD!r} metadata record: not a fusekin skeleton "
                                "stream (write one with `fusekin export-mcap`)")
    meta = records[-1].metadata
    if meta.get("version") != "1":
        raise FormatError(path, f"{CALIBRATION_RECORD} version {meta.get('version')!r}, expected '1'")
    try:
        return json.loads(meta["json"])
    except (KeyError, json.JSONDecodeError) as exc:
        raise FormatError(path, f"{CALIBRATION_RECORD} record: bad JSON ({exc})") from None


def open_skeleton_mcap(path) -> SkeletonFile:
    """Read the channels, calibration record and summary of a fusekin skeleton MCAP file.

    Raises
    ------
    FormatError
        Not an MCAP file, no calibration record, a pose that is not 3x3 / 3, a channel of another
        schema than ``fusekin.KinectSkeleton`` under ``/kinect/``, or a sensor without a pose.
    """
    path = check_input_file(path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise FormatError(path, f"cannot read: {exc.strerror or exc}") from None
    with fh:
        reader = _reader(fh, path)
        try:
            cal = _calibration(path, reader)
            summary = reader.get_summary()
        except FormatError:
            raise
        except _mcap_errors() as exc:
            raise FormatError(path, f"damaged MCAP file ({type(exc).__name__}: {exc})") from None
    try:
        sensors_cal = dict(cal["sensors"])
        bl = cal.get("bone_lengths_m")
        bone_lengths = None if bl is None else np.array(bl, float)
        origin = float(cal["time_origin_s"])
        raw_poses = {name: (np.asarray(p["R"], float), np.asarray(p["t"], float)) for name, p in sensors_cal.items()}
    except (KeyError, TypeError, ValueError) as exc:
        raise FormatError(path, f"{CALIBRATION_RECORD}: missing or malformed field ({exc})") from None
    _check_calibration_numbers(path, origin, bone_lengths)
    poses = {}
    for name, (R, t) in raw_poses.items():
        if R.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(t).all()):
            raise FormatError(path, f"{CALIBRATION_RECORD}: sensor {name!r} pose must be a finite 3x3 R and 3-vector t")
        poses[name] = RigidTransform(R, t)
    sensors, n = [], -1
    if summary is not None:
        for cid, ch in summary.channels.items():
            if not ch.topic.startswith(TOPIC_PREFIX):
                continue
            schema = summary.schemas.get(ch.schema_id)
            if schema is None or schema.name != SCHEMA_NAME or ch.message_encoding != "json":
                raise FormatError(path, f"channel {ch.topic}: expected schema {SCHEMA_NAME} in json")
            name = ch.metadata.get("sensor") or ch.topic[len(TOPIC_PREFIX):-len(TOPIC_SUFFIX)]
            if name not in poses:
                raise FormatError(path, f"channel {ch.topic}: sensor {name!r} has no pose in {CALIBRATION_RECORD}")
            sensors.append(name)
        if summary.statistics is not None:
            st = summary.statistics
            check_times(origin + np.array([st.message_start_time, st.message_end_time]) * 1e-9, path,
                        "message log time")
            n = sum(summary.statistics.channel_message_counts.get(cid, 0) for cid, ch in summary.channels.items()
                    if ch.topic.startswith(TOPIC_PREFIX))
    else:
        sensors = list(poses)
    offsets = cal.get("joint_offsets") or {}
    if not isinstance(offsets, dict) or not set(offsets) <= set(poses):
        raise FormatError(path, f"{CALIBRATION_RECORD}: joint_offsets must map sensors with a pose "
                                "to their calibration")
    return SkeletonFile(path, tuple(sensors), poses, bone_lengths, str(cal.get("space", "lab")), origin,
                        str(cal.get("source", "")), n, offsets, _self_calibration(path, cal, poses))


def _self_calibration_record(sc: dict) -> dict:
    """``self_calibration`` as the record's plain JSON."""
    return {"systematic": bool(sc.get("systematic", False)),
            "sd_scale": {k: np.asarray(v, float).tolist() for k, v in (sc.get("sd_scale") or {}).items()}}


def _self_calibration(path, cal: dict, poses: dict) -> dict:
    """The record's ``self_calibration``, checked: per sensor with a pose 25 positive finite sd multipliers."""
    sc = cal.get("self_calibration")
    if sc is None:
        return {}
    try:
        scale = {str(k): np.array(v, float) for k, v in dict(sc.get("sd_scale") or {}).items()}
        systematic = bool(sc.get("systematic", False))
    except (AttributeError, TypeError, ValueError) as exc:
        raise FormatError(path, f"{CALIBRATION_RECORD}: malformed self_calibration ({exc})") from None
    for k, v in scale.items():
        if k not in poses or v.shape != (N_JOINTS,) or not (np.isfinite(v).all() and (v > 0).all()):
            raise FormatError(path, f"{CALIBRATION_RECORD}: self_calibration sd_scale of {k!r} must be "
                                    f"{N_JOINTS} positive numbers for a sensor with a pose")
    return {"systematic": systematic, "sd_scale": scale}


def _check_calibration_numbers(path, origin: float, bone_lengths) -> None:
    """``time_origin_s`` finite and within ``LIMITS["max_abs_time_s"]`` (1e308 made replay loop for
    ever: the output ticks stopped advancing); bone lengths finite, positive, one per model bone."""
    if not np.isfinite(origin) or abs(origin) > LIMITS["max_abs_time_s"]:
        raise FormatError(path, f"{CALIBRATION_RECORD}: time_origin_s {origin:.6g} is not a time within "
                                f"+-{LIMITS['max_abs_time_s']:.0e} s")
    if bone_lengths is not None:
        n_bones = len(kinect_model().bones)
        if bone_lengths.shape != (n_bones,) or not (np.isfinite(bone_lengths).all() and (bone_lengths > 0).all()):
            raise FormatError(path, f"{CALIBRATION_RECORD}: bone_lengths_m must be {n_bones} positive "
                                    f"numbers, got shape {bone_lengths.shape}")


def _decode(path, i, topic, data: bytes) -> tuple[float, np.ndarray, np.ndarray]:
    try:
        msg = json.loads(data)
        joints = np.array(msg["joints"], float)
        state = np.asarray(msg["state"])
        t_dev = float(msg["device_time_s"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise FormatError(path, f"message {i} on {topic}: not a {SCHEMA_NAME} ({exc})", line=None) from None
    if joints.shape != (N_JOINTS, 3) or state.shape != (N_JOINTS,):
        raise FormatError(path, f"message {i} on {topic}: expected 25 joints of 3 coordinates and 25 states, "
                                f"got {joints.shape} and {state.shape}")
    if state.dtype.kind not in "iu" or not ((state >= 0) & (state <= 2)).all():
        raise FormatError(path, f"message {i} on {topic}: TrackingState must be 0, 1 or 2")
    return t_dev, joints, state.astype(np.int8)


def iter_skeleton_messages(path, header: SkeletonFile | None = None) -> Iterator[SkeletonMessage]:
    """The skeleton messages of a file in log-time order, one at a time (memory does not grow with
    the file).

    Raises
    ------
    FormatError
        On a message that does not follow the schema (naming its index and topic), or a damaged file
        (naming how many messages were read before the damage).
    """
    path = Path(path)
    header = header or open_skeleton_mcap(path)
    origin = header.time_origin_s
    with open(path, "rb") as fh:
        reader = _reader(fh, path)
        i, first = 0, None
        it = reader.iter_messages(log_time_order=True)
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except _mcap_errors() as exc:
                raise FormatError(path, f"damaged MCAP file after {i} messages ({type(exc).__name__}: {exc})") from None
            _, channel, message = item
            if not channel.topic.startswith(TOPIC_PREFIX):
                continue
            sensor = channel.metadata.get("sensor") or channel.topic[len(TOPIC_PREFIX):-len(TOPIC_SUFFIX)]
            if sensor not in header.poses:
                raise FormatError(path, f"message {i} on {channel.topic}: sensor {sensor!r} has no pose")
            t_dev, joints, state = _decode(path, i, channel.topic, message.data)
            t = origin + message.log_time * 1e-9
            first = t if first is None else first
            if not abs(t_dev) <= LIMITS["max_abs_time_s"] or t - first > LIMITS["max_span_s"]:
                raise FormatError(path, f"message {i} on {channel.topic}: device_time_s {t_dev:.6g} or log "
                                        f"time {t - first:.6g} s after the first message is beyond fusekin's "
                                        f"bounds (+-{LIMITS['max_abs_time_s']:.0e} s, "
                                        f"{LIMITS['max_span_s']:g} s span)")
            yield SkeletonMessage(t, sensor, t_dev, joints, state)
            i += 1


def read_skeleton_recordings(path) -> tuple[SkeletonFile, dict]:
    """Every sensor's frames of a skeleton MCAP file as :class:`~fusekin.recording.KinectRecording`.

    Returns
    -------
    header : SkeletonFile
    recordings : dict
        ``sensor -> KinectRecording`` with ``t`` the sensor's own stamps (``device_time_s``, as a Kinect
        CSV's ``time_s``) and ``meta["stream_t"]`` the frames' times on the stream's common clock.
    """
    from fusekin.recording import KinectRecording

    header = open_skeleton_mcap(path)
    per: dict = {s: ([], [], [], []) for s in header.sensors}
    for m in iter_skeleton_messages(path, header):
        t_dev, t_log, joints, state = per.setdefault(m.sensor, ([], [], [], []))
        t_dev.append(m.device_time_s)
        t_log.append(m.t)
        joints.append(m.joints)
        state.append(m.state)
    recs = {}
    for s, (t_dev, t_log, joints, state) in per.items():
        n = len(t_dev)
        check_times(np.asarray(t_dev, float), f"{path}#{s}", "device_time_s")
        xyz, st = np.asarray(joints, float).reshape(n, N_JOINTS, 3), np.asarray(state, np.int8).reshape(n, N_JOINTS)
        bad = implausible_as_missing(xyz, f"{path}#{s}")
        xyz[bad], st[bad] = np.nan, 0
        recs[s] = KinectRecording(np.asarray(t_dev, float), xyz, st, source=f"{path}#{s}",
                                  format="mcap", meta={"sensor": s, "stream_t": np.asarray(t_log, float)})
    return header, recs


def read_mcap_kinect(path):
    """The one sensor of a single-sensor skeleton MCAP file, as a KinectRecording (the reader that
    ``fusekin.io.read`` uses; a file of several sensors is a case for ``fusekin replay``).

    Raises
    ------
    FormatError
        When the file holds no sensor or more than one.
    """
    header, recs = read_skeleton_recordings(path)
    if len(recs) != 1:
        raise FormatError(path, f"holds {len(recs)} sensors ({', '.join(recs) or 'none'}), not one: "
                                "fuse a multi-sensor stream with `fusekin replay`")
    return next(iter(recs.values()))
