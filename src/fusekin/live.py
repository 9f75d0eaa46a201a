"""Live angles: the segment frames and joint angles of every output tick of the online fuser, computed
causally (from that tick's fused skeleton and, for the unwrapping, the ticks before it), and the replay
that writes them with the fused skeleton to an output MCAP (:mod:`fusekin.io.live_mcap`).

Every tick's angles go through one function, :func:`tick_angles` (joints, their covariance, an optional
segment-frame calibration -> angles, sd): the joints -> segment frames (:func:`fusekin.frames.kinect.
kinect_segment_frames`) -> joint angles (:func:`fusekin.angles.joint_angles`) path of the offline
pipeline, applied to one frame. :class:`LiveAngles` adds what the offline path does over a whole trial
and a tick cannot see alone: the Euler angles unwrapped against the previous tick's, as
:func:`fusekin.angles.euler_unwrapped` unwraps a trial. So the live angles at a tick equal the batch
functions applied to the fused skeleton up to that tick.

Techniques: the six, memoryless (Three Points, the default, takes each frame from three joints; the
axis-only techniques from the segment axis alone, with their switch points). The offline
``--continuous`` variant of the axis-only techniques has no online counterpart here: it is not offered
live. (The online parallel transport of :mod:`fusekin.frames.transport` carries a static trial's
frames, which a stream does not hold.)
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusekin.angle_sd import angle_sd
from fusekin.angles import angle_columns, joint_angles
from fusekin.errors import OutputError
from fusekin.frames.kinect import METHODS, kinect_segment_frames
from fusekin.io.live_mcap import FRAME_ID, fused_mcap_output
from fusekin.io.mcap import open_skeleton_mcap
from fusekin.io.output_paths import check_output_path
from fusekin.models import body_model
from fusekin.pipeline import technique_space
from fusekin.realtime import ReplayResult, replay_mcap
from fusekin.skeleton import SkeletonFrame

DEFAULT_TECHNIQUE = "TP"


def tick_angles(joints, cov, calibration=None, *, method: str = DEFAULT_TECHNIQUE, model: dict | None = None,
                space: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The joint angles of one tick and their standard deviations: the live path's one angle function.

    Parameters
    ----------
    joints : array_like, shape (1, 25, 3)
        Fused joints, m (lab space), NaN where unknown.
    cov : array_like, shape (1, 25, 3, 3), or None
        Their covariance, m^2, in the joints' space (rotated into ``space`` as ``space @ cov @ space.T``);
        None: no sd.
    calibration : array_like, shape (S, 3, 3), optional
        Per segment a constant rotation C applied to the Kinect-derived frame as ``R C`` (a
        segment-frame calibration; None: the raw frames).
    method : str
        Technique, ``TP HH EB SP SF PM``.
    model : dict, optional
        Body model (default ``models/body11.toml``).
    space : ndarray, shape (3, 3), optional
        Rotation applied to the joints first (:func:`fusekin.pipeline.technique_space`: where the
        axis-only techniques' switch points fall; TP's angles do not depend on it).

    Returns
    -------
    angles : ndarray, shape (1, J, 3)
        Degrees, per joint its Euler sequence (:func:`fusekin.angles.joint_angles`), wrapped to the
        sequence's principal range (:class:`LiveAngles` unwraps them over ticks); NaN where undefined.
    sd : ndarray, shape (1, J, 3)
        Degrees, 1-sigma: ``cov`` propagated through the same frames and angles by
        :func:`fusekin.angle_sd.angle_sd` (the unscented transform of the offline sd); NaN without ``cov``.

    Examples
    --------
    >>> import numpy as np
    >>> j = np.random.default_rng(1).normal(size=(1, 25, 3))
    >>> a, sd = tick_angles(j, np.zeros((1, 25, 3, 3)))
    >>> a.shape, float(np.nanmax(sd))
    ((1, 10, 3), 0.0)
    """
    model = body_model() if model is None else model
    j = np.asarray(joints, dtype=float)
    Q = np.eye(3) if space is None else np.asarray(space, dtype=float)
    C = None if calibration is None else np.asarray(calibration, dtype=float)

    def angles_of(x):
        R, _ = kinect_segment_frames(x, method, model)
        return joint_angles(R if C is None else R @ C, model)

    j = j @ Q.T
    angles = angles_of(j)
    if cov is None:
        return angles, np.full_like(angles, np.nan)
    # the offline sd's unscented transform (fusekin.angle_sd), on this tick alone: the frames of a
    # tick depend on that tick only (no --continuous online)
    sd = angle_sd(j, Q @ np.asarray(cov, dtype=float) @ Q.T, angles_of, memoryless=True)
    return angles, sd


def angle_names(model: dict | None = None) -> list[str]:
    """``<joint>:<axis>`` of every live angle, in the order of :func:`tick_angles`' (J, 3) flattened."""
    return [":".join(c.split(":")[::2]) for c in angle_columns(["-"], model)]


class LiveAngles:
    """Per-tick angles with the offline path's unwrapping, one :class:`~fusekin.skeleton.SkeletonFrame`
    at a time.

    Parameters
    ----------
    method : str
        Technique (default TP).
    calibration : array_like, shape (S, 3, 3), optional
        As :func:`tick_angles`.
    vertical : str
        The joints' vertical axis (``"z"`` for a lab, ``"y"`` for a Kinect camera space), for
        :func:`fusekin.pipeline.technique_space`.
    model : dict, optional

    Notes
    -----
    Unwrapping: each angle is moved by the multiple of 360 degrees that brings it within 180 degrees of
    the same angle at the last tick where that joint was defined; what ``np.unwrap`` does over a
    trial's defined frames (:func:`fusekin.angles.euler_unwrapped`), one tick at a time.
    """

    def __init__(self, method: str = DEFAULT_TECHNIQUE, calibration=None, vertical: str = "z",
                 model: dict | None = None):
        if method not in METHODS:
            raise ValueError(f"unknown technique {method!r}; expected one of {', '.join(METHODS)}")
        self.method, self.calibration = method, calibration
        self.model = body_model() if model is None else model
        self.space = technique_space(vertical)
        self.names = angle_names(self.model)
        self.prev = None

    def __call__(self, frame: SkeletonFrame) -> tuple[np.ndarray, np.ndarray]:
        """Angles (J, 3) and sd (J, 3) of one tick, degrees."""
        a, sd = tick_angles(frame.joints[None], frame.cov[None], self.calibration, method=self.method,
                            model=self.model, space=self.space)
        a, sd = a[0], sd[0]
        if self.prev is None:
            self.prev = np.full_like(a, np.nan)
        ok = np.isfinite(a) & np.isfinite(self.prev)
        a[ok] += 360.0 * np.round((self.prev[ok] - a[ok]) / 360.0)
        self.prev = np.where(np.isfinite(a), a, self.prev)
        return a, sd


@dataclass
class LiveResult:
    """What :func:`replay_live` produced: the replay (its skeleton, latencies and fuser), the angles and
    sd of every tick (N, J, 3) degrees with their names, the wall time of each tick's angle step (N,) s,
    and the output path."""

    replay: ReplayResult
    angles: np.ndarray
    angles_sd: np.ndarray
    names: list
    angle_s: np.ndarray
    out: Path | None = None

    def summary(self) -> dict:
        """:meth:`fusekin.realtime.ReplayResult.latency_summary` plus the angle step's median per tick
        (microseconds)."""
        s = self.replay.latency_summary()
        s["angle_median_us"] = float(np.median(self.angle_s) * 1e6) if self.angle_s.size else float("nan")
        return s


def _refuse_input_as_output(path, out) -> Path:
    out = check_output_path(out)
    if out.exists() and Path(path).exists() and out.samefile(path):
        raise OutputError(out, "is the input stream; fusekin never writes over its input (choose another --out)")
    return out


def replay_live(path, out, method: str = DEFAULT_TECHNIQUE, speed: float | None = None, params=None,
                rate_hz: float = 30.0, vertical: str | None = None, calibration=None, status=None) -> LiveResult:
    """Replay a skeleton MCAP stream through the online fuser and write every tick's fused skeleton,
    joint angles and 3-D scene to ``out`` (:mod:`fusekin.io.live_mcap`), atomically.

    Parameters
    ----------
    path : str or Path
        Input stream (:mod:`fusekin.io.mcap`).
    out : str or Path
        Output MCAP; replaced if it exists (as every fusekin file output), never the input itself.
    method : str
        Technique (default TP).
    speed, params, rate_hz, status
        As :func:`fusekin.realtime.replay_mcap`.
    vertical : str, optional
        The joints' vertical axis; default ``"z"`` for a lab-space stream, ``"y"`` for one in a Kinect's
        camera space.
    calibration : array_like, shape (S, 3, 3), optional
        Segment-frame calibration (:func:`tick_angles`).

    Returns
    -------
    LiveResult

    Raises
    ------
    FormatError
        A damaged stream (nothing is written).
    """
    header = open_skeleton_mcap(path)
    out = _refuse_input_as_output(header.path, out)
    lab = header.space == "lab"
    live = LiveAngles(method, calibration, vertical or ("z" if lab else "y"))
    frame_id = FRAME_ID if lab else header.space.replace(" ", "_")
    angles, sds, cost = [], [], []
    record = {"input": Path(path).name, "rate_hz": rate_hz, "space": header.space,
              "calibration": "none" if calibration is None else "given",
              "sd_deg": "1-sigma, deg: the fused covariance through the unscented transform of fusekin.angle_sd (null where undefined)"}
    with fused_mcap_output(out, live.names, method, header.time_origin_s, frame_id, record) as w:
        def sink(ticks):
            for f in ticks:
                c0 = time.perf_counter()
                a, sd = live(f)
                cost.append(time.perf_counter() - c0)
                w.write(f.t, f.joints, f.sd, f.flags, a, sd)
                angles.append(a)
                sds.append(sd)

        res = replay_mcap(path, speed, params, rate_hz, sink=sink, status=status)
    J = len(live.names) // 3
    return LiveResult(res, np.array(angles).reshape(-1, J, 3), np.array(sds).reshape(-1, J, 3), live.names,
                      np.array(cost), out)


__all__ = ["DEFAULT_TECHNIQUE", "LiveAngles", "LiveResult", "angle_names", "replay_live", "tick_angles"]
