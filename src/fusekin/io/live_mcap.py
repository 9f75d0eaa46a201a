"""The live output MCAP of ``fusekin replay --out OUT.mcap``: the fused skeleton, the joint angles and
a 3-D scene of every output tick, written one tick at a time (docs/formats.md sec. 5a).

Channels (an extension of the skeleton-stream layout of :mod:`fusekin.io.mcap`; its channels and record
are unchanged and not repeated here):

* ``/fused/skeleton``, encoding ``json``, schema ``fusekin.FusedSkeleton`` (JSON Schema,
  :data:`FUSED_SCHEMA`): ``t_s`` (the tick's time on the stream's common clock, s), the 25 ``joints``
  (m, in the space of the input's poses, normally the lab), their ``sd`` (m, ``sqrt(trace(cov) / 3)``
  as ``fused.csv``) and ``flags`` (:attr:`fusekin.skeleton.Skeleton.flags`);
* ``/fused/angles``, encoding ``json``, schema ``fusekin.JointAngles`` (:data:`ANGLES_SCHEMA`): ``t_s``,
  the ``technique`` and one ``{"name": "<joint>:<axis>", "value_deg", "sd_deg"}`` per angle (``null``
  where undefined; ``sd_deg`` the 1-sigma uncertainty, :func:`fusekin.live.tick_angles`);
* ``/fused/scene``, encoding ``protobuf``, schema ``foxglove.SceneUpdate`` (its ``FileDescriptorSet``
  from the ``foxglove-schemas-protobuf`` package): one entity ``fused_skeleton`` per tick in frame
  :data:`FRAME_ID`, a sphere per joint and a line list of the Kinect bones, which Foxglove's 3D panel
  draws;
* a metadata record ``fusekin.live`` (``version`` "1", ``json``): the technique, the names of the
  joints and angles, the frame id, the time origin, the input and what the sd columns hold.

Every message's ``log_time`` (= ``publish_time``) is the tick's time in ns after the input stream's
``time_origin_s``, as the input's channels, so input and output open side by side in one timeline.
"""
from __future__ import annotations

import json
from contextlib import contextmanager

import numpy as np

from fusekin.errors import FusekinError
from fusekin.io.mcap import _nulls
from fusekin.io.output_paths import atomic_output
from fusekin.models import kinect_model
from fusekin.skeleton import FLAG_PREDICTED

SKELETON_TOPIC = "/fused/skeleton"
ANGLES_TOPIC = "/fused/angles"
SCENE_TOPIC = "/fused/scene"
LIVE_RECORD = "fusekin.live"
FRAME_ID = "lab"
ENTITY_ID = "fused_skeleton"
JOINT_RADIUS_M = 0.02
BONE_THICKNESS_M = 0.01
# RGBA: measured joints blue; a tick no frame updated (FLAG_PREDICTED) orange; bones grey
COLOR_MEASURED = (0.12, 0.47, 0.71, 1.0)
COLOR_PREDICTED = (1.0, 0.5, 0.05, 1.0)
COLOR_BONE = (0.6, 0.6, 0.6, 1.0)

_NUMBER_OR_NULL = {"type": ["number", "null"]}

#: JSON Schema of a ``/fused/skeleton`` message.
FUSED_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "fusekin.FusedSkeleton",
    "description": "One output tick of fusekin's online fuser (docs/formats.md sec. 5a): JointType order, "
                   "metres, the space of the input stream's poses",
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "tick time on the stream's common clock, s"},
        "joints": {"type": "array", "minItems": 25, "maxItems": 25,
                   "items": {"type": "array", "minItems": 3, "maxItems": 3, "items": _NUMBER_OR_NULL}},
        "sd": {"type": "array", "minItems": 25, "maxItems": 25, "items": _NUMBER_OR_NULL,
               "description": "per joint sqrt(trace(cov) / 3), m"},
        "flags": {"type": "integer", "minimum": 0,
                  "description": "bits: 1 no frame updated any joint since the previous tick (FLAG_PREDICTED)"},
    },
    "required": ["t_s", "joints", "sd", "flags"],
}

#: JSON Schema of a ``/fused/angles`` message.
ANGLES_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "fusekin.JointAngles",
    "description": "The joint angles of one output tick (docs/formats.md sec. 5a and 6), degrees",
    "type": "object",
    "properties": {
        "t_s": {"type": "number"},
        "technique": {"type": "string"},
        "angles": {"type": "array", "items": {
            "type": "object",
            "properties": {"name": {"type": "string", "description": "<joint>:<axis>"},
                           "value_deg": _NUMBER_OR_NULL, "sd_deg": _NUMBER_OR_NULL},
            "required": ["name", "value_deg", "sd_deg"]}},
    },
    "required": ["t_s", "technique", "angles"],
}


def scene_descriptor_set() -> bytes:
    """The serialised ``google.protobuf.FileDescriptorSet`` of ``foxglove.SceneUpdate`` and every file
    it depends on: the schema data MCAP's protobuf profile asks for.

    Raises
    ------
    FusekinError
        Without the ``foxglove-schemas-protobuf`` package (the ``live`` extra), saying how to install it.
    """
    try:
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    except ImportError:
        raise FusekinError("the live MCAP output draws its 3-D scene with Foxglove's protobuf schemas: "
                           "pip install 'fusekin[live]' (foxglove-schemas-protobuf)") from None
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    fds, seen = FileDescriptorSet(), set()

    def add(f):                  # dependencies first: a reader can load the files in order
        if f.name not in seen:
            seen.add(f.name)
            for d in f.dependencies:
                add(d)
            f.CopyToProto(fds.file.add())

    add(SceneUpdate.DESCRIPTOR.file)
    return fds.SerializeToString()


class _Scene:
    """The ``foxglove.SceneUpdate`` of each tick: a sphere per finite joint, a LINE_LIST of the bones
    whose two ends are finite. The message is built once per set of visible joints (and colour) and
    then only its coordinates are set: a quarter of the cost of building it anew at every tick."""

    def __init__(self, frame_id: str, bones):
        self.frame_id, self.bones = frame_id, bones
        self.key = None

    def _build(self, ok: np.ndarray, predicted: bool) -> None:
        from foxglove_schemas_protobuf.Color_pb2 import Color
        from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        self.msg = SceneUpdate()
        self.entity = self.msg.entities.add(id=ENTITY_ID, frame_id=self.frame_id)
        color = dict(zip("rgba", COLOR_PREDICTED if predicted else COLOR_MEASURED, strict=True))
        self.joint_idx = np.flatnonzero(ok)
        for _ in self.joint_idx:
            sp = self.entity.spheres.add(color=Color(**color))
            sp.pose.orientation.w = 1.0
            sp.size.x = sp.size.y = sp.size.z = 2 * JOINT_RADIUS_M
        line = self.entity.lines.add(type=LinePrimitive.LINE_LIST, thickness=BONE_THICKNESS_M,
                                     color=Color(**dict(zip("rgba", COLOR_BONE, strict=True))))
        line.pose.orientation.w = 1.0
        self.point_idx = np.array([j for a, b in self.bones if ok[a] and ok[b] for j in (a, b)], dtype=int)
        for _ in self.point_idx:
            line.points.add()
        self.spheres, self.points = list(self.entity.spheres), list(line.points)

    def __call__(self, log_ns: int, joints: np.ndarray, flags: int) -> bytes:
        ok = np.isfinite(joints).all(axis=1)
        key = (ok.tobytes(), bool(flags & FLAG_PREDICTED))
        if key != self.key:
            self._build(ok, key[1])
            self.key = key
        self.entity.timestamp.FromNanoseconds(log_ns)
        for sp, (x, y, z) in zip(self.spheres, joints[self.joint_idx].tolist(), strict=True):
            p = sp.pose.position
            p.x, p.y, p.z = x, y, z
        for p, (x, y, z) in zip(self.points, joints[self.point_idx].tolist(), strict=True):
            p.x, p.y, p.z = x, y, z
        return self.msg.SerializeToString()


def _null_list(a) -> list:
    """An array as nested lists with None for every non-finite value (JSON has no NaN)."""
    a = np.asarray(a, dtype=float)
    o = a.astype(object)
    o[~np.isfinite(a)] = None
    return o.tolist()


class FusedMcapWriter:
    """Writes the ticks of a live replay to an open binary file (see :func:`fused_mcap_output`).

    Parameters
    ----------
    fh : binary file object
    angle_names : sequence of str
        ``<joint>:<axis>``, in the order of the angles' flattened (J * 3) values.
    technique : str
    time_origin_s : float
        Common-clock time of log time 0 (the input stream's).
    frame_id : str
        The Foxglove frame of the scene (the space of the joints).
    record : dict
        Further keys of the ``fusekin.live`` record.
    """

    def __init__(self, fh, angle_names, technique: str, time_origin_s: float, frame_id: str = FRAME_ID,
                 record: dict | None = None):
        from mcap.writer import Writer

        self.w = Writer(fh)
        self.w.start(profile="", library="fusekin")
        self.angle_names = list(angle_names)
        self.technique, self.origin, self.frame_id = technique, float(time_origin_s), frame_id
        self.scene = _Scene(frame_id, [(int(a), int(b)) for a, b in kinect_model().bones])
        self.ticks = 0
        js = [self.w.register_schema(s["title"], "jsonschema", json.dumps(s).encode())
              for s in (FUSED_SCHEMA, ANGLES_SCHEMA)]
        scene = self.w.register_schema("foxglove.SceneUpdate", "protobuf", scene_descriptor_set())
        self.ch_skel = self.w.register_channel(SKELETON_TOPIC, "json", js[0])
        self.ch_ang = self.w.register_channel(ANGLES_TOPIC, "json", js[1])
        self.ch_scene = self.w.register_channel(SCENE_TOPIC, "protobuf", scene)
        meta = {"technique": technique, "time_origin_s": self.origin, "frame_id": frame_id,
                "joints": list(kinect_model().joints), "angles": self.angle_names, **(record or {})}
        self.w.add_metadata(LIVE_RECORD, {"version": "1", "json": json.dumps(_nulls(meta), allow_nan=False)})

    def write(self, t: float, joints, sd, flags: int, angles, angles_sd) -> None:
        """One tick: ``t`` s on the common clock, ``joints`` (25, 3) m, ``sd`` (25,) m, ``flags``,
        ``angles`` and ``angles_sd`` (J, 3) degrees (NaN where undefined)."""
        ns = int(round((t - self.origin) * 1e9))
        joints = np.asarray(joints, float)
        skel = {"t_s": float(t), "joints": _null_list(joints), "sd": _null_list(sd), "flags": int(flags)}
        ang = {"t_s": float(t), "technique": self.technique,
               "angles": [{"name": n, "value_deg": v, "sd_deg": s} for n, v, s in
                          zip(self.angle_names, _null_list(np.ravel(angles)), _null_list(np.ravel(angles_sd)),
                              strict=True)]}
        for ch, data in ((self.ch_skel, _json(skel)), (self.ch_ang, _json(ang)),
                         (self.ch_scene, self.scene(ns, joints, int(flags)))):
            self.w.add_message(ch, ns, data, ns, sequence=self.ticks)
        self.ticks += 1

    def finish(self) -> None:
        self.w.finish()


def _json(msg: dict) -> bytes:
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


@contextmanager
def fused_mcap_output(path, angle_names, technique: str, time_origin_s: float, frame_id: str = FRAME_ID,
                      record: dict | None = None):
    """A :class:`FusedMcapWriter` on ``path``, written atomically (:func:`fusekin.io.output_paths.atomic_output`):
    the file appears, complete, only when the block ends without an exception."""
    scene_descriptor_set()                   # the schemas are there, before any file is opened
    with atomic_output(path, "wb") as fh:
        w = FusedMcapWriter(fh, angle_names, technique, time_origin_s, frame_id, record)
        yield w
        w.finish()


__all__ = ["ANGLES_SCHEMA", "ANGLES_TOPIC", "FRAME_ID", "FUSED_SCHEMA", "FusedMcapWriter", "LIVE_RECORD",
           "SCENE_TOPIC", "SKELETON_TOPIC", "fused_mcap_output", "scene_descriptor_set"]
