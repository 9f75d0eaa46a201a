"""fusekin on real recordings: UI-PRMD, Kinect v2 against Vicon joint angles of the same repetitions.

UI-PRMD (Vakanski, Jun, Paul, Baker 2018, "A Data Set of Human Body Movements for Physical Rehabilitation
Exercises", Data 3(1):2; ODC PDDL 1.0) recorded ten rehabilitation exercises with one Kinect v2 and a
Vicon system with the 39 Plug-in Gait markers; each episode (one repetition) was segmented separately in
each system, so the two are not frame-aligned and their durations differ (by up to a factor 2: m02 e01's
Vicon episode holds only the return half of the step).

The comparison, per episode:
- Kinect: the six orthogonalisation techniques (TP HH EB SP SF PM) on the Kinect joints in the Kinect's
  own camera space, as the study did (Matias 2016): body11 segments, with the overrides of
  ``models/body_pig39.toml`` ``[uiprmd.kinect_segment.*]`` (UI-PRMD's skeleton has no thumbs);
- Vicon: the marker-based frames of ``models/body_pig39.toml`` (Plug-in Gait markers, joint centres by
  its ``[point.*]`` rules, :mod:`fusekin.frames.joint_centres`), in the lab frame; no static trial
  exists (``frame_calibration="neutral"`` takes the episode's first still frames instead);
- both decomposed with the same joint table (body11's, ZXY, with the per-movement shoulder sequence of
  ``[uiprmd.movement.*] euler``), each time-normalised to 0-100 % of its own episode (101 samples), and
  compared by Pearson r and RMSE per joint, technique and axis.
The Kinect and Vicon segment axes come from different landmarks, so the angles differ by offsets (which
RMSE counts and r does not) and by some cross-talk between axes. The axis-only techniques (HH EB SP SF PM)
place a segment's xi and eta wherever their tangent rule puts them relative to the camera axes, not
anatomically: for the upright segments of a subject facing the sensor, SF's tangent is the subject's
left, EB's the anterior direction, and HH, SP and PM sit on their switch or singular point, so their
angles can carry the opposite sign (r near -1) or another axis's rotation; nothing here corrects that.

``fusekin study uiprmd ROOT`` prints the README's table (:func:`study`).
"""
from __future__ import annotations

import re
import warnings
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fusekin.angles import angle_axes, joint_angles
from fusekin.errors import FormatError
from fusekin.frames.anatomical import anatomical_frames, mb_points
from fusekin.frames.joint_centres import body_model_rules, derive
from fusekin.frames.kinect import kinect_segment_frames
from fusekin.frames.orthogonalization import METHODS
from fusekin.io.output_paths import atomic_output
from fusekin.io.uiprmd import read_uiprmd_kinect, read_uiprmd_vicon
from fusekin.kinematics import start_angles
from fusekin.models import body_model, load_model, settings
from fusekin.preprocess import detect_movement, fill_gaps, time_normalise
from fusekin.recording import KinectRecording, MarkerRecording
from fusekin.report.tables import uiprmd_markdown, uiprmd_median_markdown
from fusekin.score import aggregate, calibrated_order, canonical_order
from fusekin.stats import pearson, rmse

#: The data set's folder layout (Vakanski et al. 2018): correct and incorrect episodes.
CORRECT_DIR = "Segmented Movements"
INCORRECT_DIR = "Incorrect Segmented Movements"
_NAME = re.compile(r"^(m\d+)_(s\d+)_(e\d+)_positions(_inc)?\.txt(\.gz)?$")

MODEL = "body_pig39"


@cache
def pig_model() -> dict:
    """The parsed ``models/body_pig39.toml`` (loaded once)."""
    return load_model(MODEL)


def _settings() -> dict:
    return pig_model()["uiprmd"]


# ----------------------------------------------------------------------------------------- episodes

class UiprmdPair(NamedTuple):
    """One UI-PRMD episode seen by both systems.

    ``episode`` is ``"e01"`` for a correct repetition and ``"e01_inc"`` for an incorrect one (the data
    set's "Incorrect Segmented Movements").
    """

    movement: str
    episode: str
    kinect_path: Path
    vicon_path: Path

    @property
    def correct(self) -> bool:
        return not self.episode.endswith("_inc")

    @property
    def subject(self) -> str:
        return _NAME.match(self.kinect_path.name).group(2)


def _find_root(root) -> Path:
    root = Path(root)
    for cand in (root, root / "ui_prmd"):
        if (cand / CORRECT_DIR).is_dir() or (cand / INCORRECT_DIR).is_dir():
            return cand
    raise FileNotFoundError(f"no UI-PRMD folders ({CORRECT_DIR!r}, {INCORRECT_DIR!r}) under {root}")


def uiprmd_pairs(root, incorrect: bool = True) -> list[UiprmdPair]:
    """The UI-PRMD episodes on disk that both systems recorded.

    Parameters
    ----------
    root : str or Path
        The UI-PRMD folder (holding ``Segmented Movements/`` and/or ``Incorrect Segmented Movements/``),
        or its parent.
    incorrect : bool
        Also list the incorrect repetitions (flagged by the ``_inc`` episode suffix).

    Returns
    -------
    list of UiprmdPair
        ``(movement, episode, kinect_path, vicon_path)`` sorted by movement, subject, then episode (correct
        before incorrect). Only episodes with the Kinect positions file, its angles file (needed by the
        forward kinematics) and the Vicon positions file; anything else is skipped.

    Raises
    ------
    FileNotFoundError
        ``root`` holds no UI-PRMD folder.
    """
    base = _find_root(root)
    out = []
    for folder, inc in ((CORRECT_DIR, False), (INCORRECT_DIR, True)):
        if inc and not incorrect:
            continue
        kdir = base / folder / "Kinect" / "Positions"
        if not kdir.is_dir():
            continue
        for kp in sorted(kdir.iterdir()):
            m = _NAME.match(kp.name)
            if m is None or bool(m.group(4)) != inc:
                continue
            angles = base / folder / "Kinect" / "Angles" / kp.name.replace("_positions", "_angles")
            vicon = base / folder / "Vicon" / "Positions" / kp.name
            if angles.is_file() and vicon.is_file():
                out.append(UiprmdPair(m.group(1), m.group(3) + ("_inc" if inc else ""), kp, vicon))
    return sorted(out, key=lambda p: (p.movement, p.subject, not p.correct, p.episode))


# ------------------------------------------------------------------------------------------ frames

def vicon_segment_frames(rec: MarkerRecording, model: dict | None = None) -> np.ndarray:
    """Marker-based segment frames of a Plug-in Gait recording, every segment from its markers.

    Short marker gaps are filled first (:func:`fusekin.preprocess.fill_gaps`); a marker the recording
    lacks is treated as never seen.

    Parameters
    ----------
    rec : MarkerRecording
        Lab space, metres (:func:`fusekin.io.uiprmd.read_uiprmd_vicon`).
    model : dict, optional
        Default ``models/body_pig39.toml``.

    Returns
    -------
    ndarray, shape (N, S, 3, 3)
        [eta zeta xi] per segment in the model's segment order (S = 11); NaN where a point is missing.
    """
    model = pig_model() if model is None else model
    filled, _ = fill_gaps(rec.markers, max_gap_frames=int(settings()["gap_fill"]["max_gap_frames"]))
    markers = {n: filled[:, i] for i, n in enumerate(rec.names)}
    rules = body_model_rules(model)
    # a marker the recording lacks is never seen: what depends on it is NaN, as in frames.markers
    used = rules.inputs.union(*(mb_points(seg) for seg in model["segment"].values())) - set(rules.rules)
    for n in used - markers.keys():
        markers[n] = np.full((rec.n_frames, 3), np.nan)
    frames = anatomical_frames({**markers, **derive(markers, rules)}, model)
    segs = list(model["segment"])
    R = np.full((rec.n_frames, len(segs), 3, 3), np.nan)
    for i, s in enumerate(segs):
        if s in frames:
            R[:, i] = frames[s][0]
    return R


AXES = ("xi", "eta", "zeta")


def _movement(movement: str | None) -> dict:
    if movement is None:
        return {}
    try:
        return _settings()["movement"][movement]
    except KeyError:
        raise FormatError(f"body model {MODEL!r}", f"no [uiprmd.movement.{movement}]") from None


@cache
def uiprmd_models(movement: str | None = None) -> tuple[dict, dict]:
    """The Kinect and the Vicon body models of a UI-PRMD movement.

    Kinect: body11's segments with the keys of ``[uiprmd.kinect_segment.<segment>]`` replaced; Vicon:
    body_pig39's segments. Both take body_pig39's joint table with the movement's ``euler`` overrides
    (``[uiprmd.movement.<m>] euler = {<joint kind> = "<sequence>"}``), so that both systems' angles are
    decomposed alike.

    Raises
    ------
    FormatError
        The two models' segment orders differ, or the movement is unknown.
    """
    pig, base = pig_model(), body_model()
    if list(pig["segment"]) != list(base["segment"]):
        raise FormatError(f"body model {MODEL!r}", "segments must be body11's, in body11's order")
    over = _settings().get("kinect_segment", {})
    euler = _movement(movement).get("euler", {})
    joints = {j: {**v, "euler": euler.get(j.rsplit("_", 1)[0], v.get("euler", "ZXY"))}
              for j, v in pig["joint"].items()}
    kin = {**base, "name": f"{base.get('name', 'body11')}+uiprmd", "joint": joints,
           "segment": {k: {**v, **over.get(k, {})} for k, v in base["segment"].items()}}
    vic = {**pig, "joint": joints}
    return kin, vic


def _xez(angles: np.ndarray, model: dict) -> np.ndarray:
    """(N, J, 3) in each joint's rotation order -> (N, J, 3) ordered xi, eta, zeta."""
    out = np.empty_like(angles)
    for k, (name, j) in enumerate(model["joint"].items()):
        axes = angle_axes(j.get("euler", "ZXY"))
        if sorted(axes) != sorted(AXES):
            raise FormatError(f"body model {model.get('name')!r}", f"joint {name!r}: a proper Euler sequence "
                              f"({j.get('euler')!r}) has no xi/eta/zeta angles; use a Cardan (Tait-Bryan) one")
        out[:, k] = angles[:, k, [axes.index(a) for a in AXES]]
    return out


def _window(signal: np.ndarray, fs: float, mode: str):
    n = signal.shape[0]
    if mode == "episode":
        return 0, n - 1
    if mode != "detect":
        raise ValueError(f"normalise must be 'episode' or 'detect', got {mode!r}")
    try:
        start, stop = detect_movement(signal, fs, **settings()["movement_detection"])
    except ValueError:
        return 0, n - 1
    return (start, stop) if stop > start else (0, n - 1)


def uiprmd_angles(kinect_rec: KinectRecording, vicon_rec: MarkerRecording, movement: str | None = None,
                  methods=METHODS, n: int = 101, normalise: str = "episode", frame_calibration: str = "none"):
    """Kinect (six techniques) and Vicon joint angles of one UI-PRMD episode, time-normalised.

    Parameters
    ----------
    kinect_rec : KinectRecording
        Camera space, metres (:func:`fusekin.io.uiprmd.read_uiprmd_kinect`).
    vicon_rec : MarkerRecording
        Lab space, metres (:func:`fusekin.io.uiprmd.read_uiprmd_vicon`).
    movement : str, optional
        ``"m01"`` ... ``"m10"``: picks the movement's Euler overrides (:func:`uiprmd_models`) and, for
        ``normalise="detect"``, its primary angle. Default: no overrides (ZXY everywhere).
    methods : sequence of str
        Kinect techniques, default ``TP HH EB SP SF PM``.
    n : int
        Samples of the normalised episode (101: 0, 1, ..., 100 %).
    normalise : {"episode", "detect"}
        ``"episode"`` (default): each system over its whole episode (the episodes are segmented
        repetitions). ``"detect"``: each over the movement that :func:`fusekin.preprocess.detect_movement`
        finds in its own primary angle of the movement's first active joint (TP for the Kinect), the
        whole episode where none is found.
    frame_calibration : {"none", "neutral"}
        ``neutral`` adds each technique calibrated on the episode's first still frames (:func:`calibrated_angles`).

    Returns
    -------
    kinect : dict of str -> ndarray, shape (n, J, 3)
        Degrees per technique, joints in body11 order (J = 10); the last axis is ordered (xi, eta, zeta)
        whatever the joint's rotation order.
    vicon : ndarray, shape (n, J, 3)
        Degrees, the marker-based reference (``models/body_pig39.toml``), same layout.
    """
    kmodel, vmodel = uiprmd_models(movement)
    va = _xez(joint_angles(vicon_segment_frames(vicon_rec, vmodel), vmodel), vmodel)
    ka = {}
    for m in methods:
        R, _ = kinect_segment_frames(kinect_rec.joints, m, kmodel)
        ka[m] = _xez(joint_angles(R, kmodel), kmodel)
    ka.update(calibrated_angles(kinect_rec, methods, kmodel, frame_calibration))
    vw, kw = (0, va.shape[0] - 1), (0, kinect_rec.n_frames - 1)
    if normalise != "episode":
        if movement is None:
            raise ValueError("normalise='detect' needs the movement (for its primary angle)")
        j = _settings()["movement"][movement]["active"][0]
        ji, ai = list(vmodel["joint"]).index(j), AXES.index(primary_axis(movement, j))
        vw = _window(va[:, ji, ai], vicon_rec.rate_hz, normalise)
        kw = _window(ka.get("TP", next(iter(ka.values())))[:, ji, ai], kinect_rec.nominal_rate_hz, normalise)
    gap = int(settings()["time_normalise"]["max_gap_frames"])
    return ({m: time_normalise(a, *kw, n, gap) for m, a in ka.items()}, time_normalise(va, *vw, n, gap))


def calibrated_angles(kinect_rec: KinectRecording, methods, kmodel: dict, frame_calibration: str) -> dict:
    """``<technique>_neutral`` -> (N, J, 3) degrees (xi, eta, zeta) on the episode's first still frames
    (:func:`fusekin.kinematics.start_angles`); empty for ``none``, ValueError for ``mb`` (no static trial)."""
    if frame_calibration not in ("none", "neutral"):
        raise ValueError(f"UI-PRMD has no static trial: frame calibration none or neutral, not {frame_calibration!r}")
    return {} if frame_calibration == "none" else {k: _xez(a, kmodel) for k, a in start_angles(
        kinect_rec.joints, kinect_rec.nominal_rate_hz, methods, kmodel).items()}


# ------------------------------------------------------------------------------------- validation

def _joint_index(model: dict) -> dict:
    return {j: i for i, j in enumerate(model["joint"])}


def primary_axis(movement: str, joint: str) -> str:
    """The primary axis of a joint in a UI-PRMD movement: ``[uiprmd.movement.<m>.primary]`` by joint
    kind (``knee``, ``hip``, ``shoulder``, ``elbow``), else ``[uiprmd.primary]``."""
    kind = joint.rsplit("_", 1)[0]
    mv = _settings()["movement"].get(movement, {})
    return mv.get("primary", {}).get(kind, _settings()["primary"][kind])


def episode_scores(kinect: dict, vicon: np.ndarray, joints=None) -> list[dict]:
    """Pearson r and RMSE (degrees, differences wrapped to +-180) per joint, technique and axis.

    Parameters
    ----------
    kinect : dict of str -> ndarray, shape (n, J, 3)
    vicon : ndarray, shape (n, J, 3)
        From :func:`uiprmd_angles` (axes xi, eta, zeta; joints in body11 order).
    joints : sequence of str, optional
        Default ``[uiprmd] joints`` (knees, hips, shoulders, elbows).

    Returns
    -------
    list of dict
        ``joint, method, axis, r, rmse`` and ``vicon_range`` (max - min of the Vicon angle, degrees: how
        much the joint moved); the episode's identifying keys are added by the caller. r is NaN where
        fewer than two normalised samples are finite in both, or either curve is constant.
    """
    idx = _joint_index(pig_model())
    joints = _settings()["joints"] if joints is None else joints
    out = []
    for j in joints:
        v = vicon[:, idx[j]]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)         # an all-NaN curve: range NaN
            span = np.nanmax(v, axis=0) - np.nanmin(v, axis=0)
        for m, k in kinect.items():
            r = pearson(k[:, idx[j]], v)
            e = rmse(k[:, idx[j]], v, period=360.0)
            out += [{"joint": j, "method": m, "axis": ax, "r": float(r[a]), "rmse": float(e[a]),
                     "vicon_range": float(span[a])} for a, ax in enumerate(AXES)]
    return out


def _order() -> dict:
    """The row and column order of the scores: ``[score]`` and the Vicon model's joints."""
    return canonical_order(settings()["score"], pig_model()["joint"])


def aggregate_episodes(records, order: dict | None = None) -> list[dict]:
    """Mean +- SD over episodes (not subjects) of the per-episode scores.

    :func:`fusekin.score.aggregate` averages trials within a subject, then takes mean +- SD over
    subjects; here each episode plays the subject's part (UI-PRMD's subset here is one subject), so
    ``mean`` and ``sd`` (ddof = 1) are over a movement's episodes and ``n_subjects`` counts episodes.
    Every row carries ``over = "episodes"`` to say so. ``order``: the rows' order
    (:func:`fusekin.score.canonical_order`), default ``[score]`` and body_pig39's joints.
    """
    recs = [{**r, "subject": f"{r['subject']}_{r['trial']}"} for r in records]
    rows = aggregate(recs, metrics=("r", "rmse", "vicon_range"), order=_order() if order is None else order)
    for row in rows:
        row["over"] = "episodes"
        row["n_episodes"] = row["n_subjects"]
    return rows


def validate_uiprmd(root, progress: Callable | None = None, include_incorrect: bool = False,
                    normalise: str = "episode", methods=METHODS, frame_calibration: str = "none"):
    """Kinect (six techniques) vs Vicon joint angles over every UI-PRMD episode on disk.

    Parameters
    ----------
    root : str or Path
        UI-PRMD folder or its parent (:func:`uiprmd_pairs`).
    progress : callable(done, total), optional
    include_incorrect : bool
        Score the incorrect repetitions too (as episodes ``eNN_inc``).
    normalise : {"episode", "detect"}
        See :func:`uiprmd_angles`; ``"detect"`` looks at the first active joint's primary angle.
    methods : sequence of str
    frame_calibration : {"none", "neutral"}
        See :func:`uiprmd_angles`: the calibrated techniques scored beside the raw ones.

    Returns
    -------
    records : list of dict
        One per episode, joint, technique and axis, the keys of :func:`fusekin.score.aggregate`
        (``subject, movement, trial, joint, method, axis``) plus ``r``, ``rmse`` (degrees), ``correct``,
        and the two episodes' durations ``kinect_s``, ``vicon_s`` (seconds: the segmentations differ).
    aggregated : list of dict
        :func:`aggregate_episodes` of the records: mean +- SD over each movement's episodes.
    """
    pairs = uiprmd_pairs(root, incorrect=include_incorrect)
    records = []
    if progress:
        progress(0, len(pairs))
    for k, p in enumerate(pairs):
        krec, vrec = read_uiprmd_kinect(p.kinect_path), read_uiprmd_vicon(p.vicon_path)
        kin, vic = uiprmd_angles(krec, vrec, p.movement, methods, 101, normalise, frame_calibration)
        ident = {"subject": p.subject, "movement": p.movement, "trial": p.episode}
        extra = {"correct": p.correct, "kinect_s": krec.n_frames / krec.nominal_rate_hz,
                 "vicon_s": vrec.n_frames / vrec.rate_hz}
        records += [{**ident, **s, **extra} for s in episode_scores(kin, vic)]
        if progress:
            progress(k + 1, len(pairs))
    return records, aggregate_episodes(records, _order())


# ----------------------------------------------------------------------------------------- report

def report_entries(aggregated) -> list[tuple[str, str, str]]:
    """(movement, joint, primary axis) of every active joint (``[uiprmd.movement.<m>] active``) that
    the aggregated rows score, in movement order."""
    have = {(r["movement"], r["joint"], r["axis"]) for r in aggregated}
    mvs = sorted({r["movement"] for r in aggregated})
    cfg = _settings()["movement"]
    return [(mv, j, primary_axis(mv, j)) for mv in mvs for j in cfg.get(mv, {}).get("active", [])
            if (mv, j, primary_axis(mv, j)) in have]


def uiprmd_report_markdown(aggregated, decimals: int | None = None, order: dict | None = None) -> str:
    """README tables: primary-axis Pearson r per technique at the knee, hip, shoulder and elbow.

    Only the joints each movement moves (:func:`report_entries`), each on its primary axis
    (:func:`primary_axis`), with the Vicon range of that angle (degrees) beside it; written by
    :func:`fusekin.report.tables.uiprmd_markdown`.

    Parameters
    ----------
    aggregated : list of dict
        :func:`aggregate_episodes` rows (``validate_uiprmd``'s second result).
    decimals : int, optional
        Default ``[score] decimals``.
    order : dict, optional
        The methods' column order; default ``[score]``'s.

    Returns
    -------
    str
        Markdown: (1) pooled over movements, per joint kind (in the order of ``[uiprmd] joints``): mean ±
        SD over the movement/joint entries of table 2 (each entry the mean over its episodes); (2) per
        movement and joint: mean ± SD over the episodes.

    Raises
    ------
    ValueError
        No active joint is scored in ``aggregated``.
    """
    cfg = _settings()
    names = {k: v.get("name", k) for k, v in cfg["movement"].items()}
    kinds = list(dict.fromkeys(j.rsplit("_", 1)[0] for j in cfg["joints"]))
    decimals = int(settings()["score"]["decimals"] if decimals is None else decimals)
    return uiprmd_markdown(aggregated, report_entries(aggregated), names, kinds, decimals, order or _order())


def study(root, out=None, include_incorrect: bool = False, progress: Callable | None = None, frame_calibration="none"):
    """The README's UI-PRMD tables from the episodes on disk (``fusekin study uiprmd``).

    Parameters
    ----------
    root : str or Path
        The UI-PRMD folder or a folder holding it (``ui_prmd/``), as :func:`uiprmd_pairs`.
    out : str or Path, optional
        Also write the Markdown there (atomically).
    include_incorrect : bool
        Score the incorrect repetitions too (:func:`validate_uiprmd`).
    progress : callable(done, total), optional
        Over episodes.
    frame_calibration : {"none", "neutral"}
        ``neutral``: each technique calibrated beside the raw one, and TP's medians raw and calibrated.

    Returns
    -------
    str
        :func:`uiprmd_report_markdown` of :func:`validate_uiprmd`.
    """
    records, aggregated = validate_uiprmd(root, progress, include_incorrect, frame_calibration=frame_calibration)
    md = uiprmd_report_markdown(aggregated, order=calibrated_order(_order(), frame_calibration))
    if frame_calibration != "none":
        md += "\n" + uiprmd_median_markdown(records, report_entries(aggregated), ("TP", f"TP_{frame_calibration}"))
    if out is not None:
        with atomic_output(Path(out)) as fh:
            fh.write(md)
    return md


__all__ = ["AXES", "CORRECT_DIR", "INCORRECT_DIR", "UiprmdPair", "aggregate_episodes", "calibrated_angles", "episode_scores",
           "pig_model", "primary_axis", "report_entries", "study", "uiprmd_angles", "uiprmd_models",
           "uiprmd_pairs", "uiprmd_report_markdown", "validate_uiprmd", "vicon_segment_frames"]
