"""fusekin: dual Kinect v2 fusion and anatomical segment orientations, validated against markers.

The names here are the notebook API: open a session, list its trials, align it, fuse a trial, compute
its joint angles, and write any of them (CSV, C3D, TRC). Every result carries its times, clock, space
and units. (The functions are named apart from the subpackages ``fusekin.align`` and
``fusekin.angles``, which a plain ``align`` or ``angles`` here would shadow.) The guide is ``docs/tutorial.py``; the file formats are in ``docs/formats.md``.

Examples
--------
The bundled example session (simulated by ``fusekin simulate quick``: not a real recording):

>>> import fusekin
>>> session = fusekin.open_session(fusekin.example_session())
>>> fusekin.trial_ids(session)
['knee_flexion_r_1', 'shoulder_abduction_r_1']
>>> run = fusekin.align_session(session)                     # reads every trial; poses, clocks, offsets
>>> fused = fusekin.fuse_trial(run, "knee_flexion_r_1", "ukf")
>>> fused.joints.shape, fused.rate_hz, fused.clock, fused.space, fused.units
((272, 25, 3), 30.0, 'reference', 'lab', 'm')
>>> ang = fusekin.trial_angles(run, "knee_flexion_r_1", "ukf")
>>> ang.rate_hz, ang.units, ang.methods
(100.0, 'deg', ['MB', 'TP', 'HH', 'EB', 'SP', 'SF', 'PM'])
>>> knee = ang.of("knee_r", "TP")                    # (N, 3): xi, eta, zeta
>>> ang.axes["knee_r"], knee.shape
(('xi', 'eta', 'zeta'), (906, 3))
>>> import tempfile, pathlib
>>> with tempfile.TemporaryDirectory() as d:
...     paths = [fusekin.write(fused, pathlib.Path(d) / n) for n in ("fused.csv", "fused.c3d", "fused.trc")]
...     names = [p.name for p in paths] + [fusekin.write(ang, pathlib.Path(d) / "angles.c3d").name]
>>> names
['fused.csv', 'fused.c3d', 'fused.trc', 'angles.c3d']
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from fusekin.errors import FormatError, FormatWarning

if TYPE_CHECKING:                       # numpy loads on first use (see __getattr__ below)
    import numpy as np

__version__ = "0.1.0"



def example_session() -> Path:
    """The bundled example session folder (``examples/session_S01``: **simulated**, two Kinects and a
    Qualisys reference, one static and two movement trials).

    Raises
    ------
    FileNotFoundError
        Outside a source checkout (the example is not installed with the package).
    """
    p = Path(__file__).resolve().parents[2] / "examples" / "session_S01"
    if not (p / "session.toml").is_file():
        raise FileNotFoundError(f"no bundled example at {p} (it lives in the source repository)")
    return p


def open_session(path):
    """Read and validate a session manifest (``session.toml`` or its folder; no data read yet).

    Returns
    -------
    fusekin.io.session.Session
        ``subject``, ``sensors``, ``kinects``, ``reference``, ``static``, ``trials``.

    Raises
    ------
    FormatError
        Missing or invalid manifest (one line naming the file and the manifest line;
        ``docs/bring-your-own-lab.md`` says how to write one).
    """
    from fusekin.io.session import read_session

    return read_session(path)


def trial_ids(session) -> list[str]:
    """The ids of a session's movement trials, in manifest order (the static trial is ``"static"``)."""
    return [t.id for t in session.trials]


def align_session(session, refine: bool = True, calibrate: bool = True):
    """Read a session's trials and align its Kinects: poses in the lab, clocks, joint offsets.

    Parameters
    ----------
    session : Session, str or Path
        A session from :func:`open_session`, or its folder.

    Returns
    -------
    fusekin.pipeline.SessionRun
        ``alignment.report()`` gives the poses, residuals and clocks that ``fusekin align`` prints.
    """
    from fusekin.pipeline import SessionRun

    return SessionRun(session if hasattr(session, "trials") else open_session(session), refine, calibrate)


@dataclass(frozen=True)
class Fused:
    """A fused skeleton of one trial.

    Attributes
    ----------
    t : ndarray, shape (K,)
        s, on ``clock`` (``"reference"``: the trial's Qualisys ``Time``), a 30 Hz grid.
    joints : ndarray, shape (K, 25, 3)
        m, in ``space`` (``"lab"``; ``"kinect"``: the first Kinect's camera space, without a reference).
    sd : ndarray, shape (K, 25), or None
        1-sigma position uncertainty, m (``ukf`` only).
    joint_names : tuple of str
        The 25 Kinect v2 joints, SDK order.
    """

    t: np.ndarray
    joints: np.ndarray
    sd: np.ndarray | None
    joint_names: tuple
    trial: str
    fusion: str
    clock: str
    space: str
    rate_hz: float
    units: str = "m"
    info: dict = field(default_factory=dict, repr=False)
    comments: tuple = ()


@dataclass(frozen=True)
class Angles:
    """Joint angles of one trial, every method.

    Attributes
    ----------
    t : ndarray, shape (N,)
        s, on ``clock``, at the reference's frames (100 Hz for the bundled Qualisys).
    values : dict
        Method (``MB``, ``TP`` ... ``PM``, ``SDK``) -> (N, 10, 3) degrees: per joint the 1st, 2nd and
        3rd rotation of its Euler sequence (``sequences``; axes named in ``axes``).
    joints : tuple of str
    sequences : dict
        Joint -> scipy intrinsic sequence over the segment columns [eta zeta xi] (``"ZXY"``: xi, eta, zeta).
    axes : dict
        Joint -> the three axis names, in rotation order.
    sd : dict
        Method -> (N, 10, 3) degrees, the 1-sigma uncertainty of ``values[method]`` (the techniques,
        with ``trial_angles(..., with_sd=True)``: :mod:`fusekin.pipeline_sd`); empty without it.
    """

    t: np.ndarray
    values: dict
    joints: tuple
    sequences: dict
    axes: dict
    trial: str
    fusion: str
    clock: str
    rate_hz: float
    units: str = "deg"
    comments: tuple = ()
    sd: dict = field(default_factory=dict)

    @property
    def methods(self) -> list[str]:
        return list(self.values)

    def of(self, joint: str, method: str) -> np.ndarray:
        """One joint's angles by one method, (N, 3) degrees in the order of ``axes[joint]``."""
        return self.values[method][:, self.joints.index(joint)]

    def table(self) -> tuple[list[str], np.ndarray]:
        """``angles.csv`` columns (``<joint>:<method>:<axis>``) and the (N, C) array in that order; then,
        where ``sd`` has methods, their ``<joint>:<method>:<axis>_sd`` columns in the same order, after
        all the angle columns (so the angle columns keep their places)."""
        import numpy as np

        cols = [f"{j}:{m}:{a}" for j in self.joints for m in self.values for a in self.axes[j]]
        arr = np.stack([self.values[m] for m in self.values], axis=2)        # (N, J, M, 3)
        arr = arr.reshape(arr.shape[0], -1)
        if self.sd:
            cols += [f"{j}:{m}:{a}_sd" for j in self.joints for m in self.sd for a in self.axes[j]]
            sd = np.stack([self.sd[m] for m in self.sd], axis=2)
            arr = np.concatenate([arr, sd.reshape(sd.shape[0], -1)], axis=1)
        return cols, arr


def _rate(t) -> float:
    import numpy as np

    return float(round(1.0 / np.median(np.diff(t)), 6)) if len(t) > 1 else float("nan")


def fuse_trial(run, trial, fusion: str = "ukf", filter_name: str = "wavelet") -> Fused:
    """Combine one trial's Kinects (``fusion``: ``"ukf"``, ``"mean"``, ``"select"`` or ``"single:SENSOR"``).

    ``trial`` is a trial id or a Trial. Raises :class:`fusekin.errors.AlignmentError` when the method
    cannot run (``select`` without a reference, an unknown sensor).
    """
    from fusekin.models import kinect_model
    from fusekin.report.text import trial_notes

    tr = run.trial(trial)
    sk = run.combined(tr, fusion, filter_name=filter_name)
    space = run.alignment.frame
    return Fused(sk.t, sk.joints, sk.sd, tuple(kinect_model().joints), tr.id, fusion,
                 "reference" if run.session.reference else "first Kinect", space, _rate(sk.t), info=sk.info,
                 comments=(f"fusekin fuse: session {run.session.subject}, trial {tr.id}, fusion {fusion}",
                           f"space: {space}; clock: reference", *trial_notes(run.alignment, tr, sk)))


def trial_angles(run, trial, fusion: str = "select", continuous: bool = False, filter_name: str = "wavelet",
                 frame_calibration: str = "none", with_sd: bool = False) -> Angles:
    """Joint angles of one trial: marker reference (``MB``), the six techniques (and ``SDK``), after
    combining the Kinects by ``fusion``. ``frame_calibration`` ``"mb"`` (against the markers' static
    frames) or ``"neutral"`` (the static pose as the neutral pose) adds each technique calibrated as
    ``<technique>_<kind>`` (``TP_neutral``), with the calibration's residual per segment in the comments.
    With ``with_sd`` each technique's angles also get their 1-sigma uncertainty (``Angles.sd``,
    :mod:`fusekin.pipeline_sd`; the ``_sd`` columns of ``angles.csv``, which ``fusekin angles`` writes by
    default: ``with_sd=True`` gives its bytes, the default its ``--no-sd``)."""
    from fusekin.angles import DEFAULT_SEQUENCE, angle_axes
    from fusekin.report.text import trial_notes

    tr = run.trial(trial)
    ta = run.angles(tr, fusion, continuous=continuous, filter_name=filter_name, frame_calibration=frame_calibration)
    notes = _calibration_notes(run, fusion, frame_calibration, continuous, filter_name)
    sd = {}
    if with_sd:
        from fusekin.pipeline_sd import session_angle_sd
        sd = session_angle_sd(run, tr, fusion, ta, continuous, filter_name)
    joints = tuple(ta.model["joint"])
    seqs = {j: ta.model["joint"][j].get("euler", DEFAULT_SEQUENCE) for j in joints}
    return Angles(ta.t, ta.angles, joints, seqs, {j: angle_axes(s) for j, s in seqs.items()}, tr.id, fusion,
                  "reference" if run.session.reference else "first Kinect", _rate(ta.t),
                  comments=(f"fusekin angles: session {run.session.subject}, trial {tr.id}, fusion {fusion}",
                            *trial_notes(run.alignment, tr, ta.combined), *notes), sd=sd)


def _calibration_notes(run, fusion, kind, continuous, filter_name) -> tuple:
    """Comment lines on a frame calibration: what it is and its residual per technique and segment."""
    if kind == "none":
        return ()
    from fusekin.models import segment_names

    cals = run.frame_calibration(fusion, kind, continuous, filter_name)
    segs = segment_names()
    return (f"frame calibration {kind} from the static trial ({'marker-based static frames' if kind == 'mb' else 'static pose = neutral pose'}); "
            "columns <technique>_" + kind + " calibrated, with limb-plane frames; residual deg per segment "
            + ", ".join(segs),
            *(f"  {m}_{kind} residual: " + " ".join(f"{x:.2f}" for x in c.residual_deg) for m, c in cals.items()))


def write(result, path) -> Path:
    """Write a :class:`Fused` or :class:`Angles` result; the format follows the suffix of ``path``:
    ``.csv`` (FORMATS sec. 7, with units and sequences in ``#`` lines), ``.c3d`` (ezc3d) or ``.trc``
    (skeletons only). Atomic: a failed write leaves nothing behind."""
    from fusekin.io.outputs import write_angles, write_fused

    if isinstance(result, Fused):
        return write_fused(path, result.t, result.joints, result.sd, result.comments,
                           meta={"trial": result.trial, "fusion": result.fusion, "space": result.space,
                                 "clock": result.clock})
    cols, table = result.table()
    return write_angles(path, result.t, table, cols, result.comments,
                        sequences={j: (result.sequences[j], result.axes[j]) for j in result.joints},
                        meta={"trial": result.trial, "fusion": result.fusion, "clock": result.clock})


__all__ = ["Angles", "FUSIONS", "FormatError", "FormatWarning", "Fused", "KinectRecording", "MarkerRecording",
           "__version__", "align_session", "example_session", "fuse_trial", "open_session", "trial_angles",
           "trial_ids", "write"]


def __getattr__(name):
    # The recording types load numpy: imported on first use, so that `import fusekin` (the CLI's first
    # step) is instant and a Ctrl-C at start-up meets the CLI's one-line handler, not an import.
    if name in ("KinectRecording", "MarkerRecording"):
        from fusekin import recording
        return getattr(recording, name)
    if name == "FUSIONS":                   # the ways of combining the Kinects (fusekin.pipeline.FUSIONS)
        from fusekin.pipeline import FUSIONS
        return FUSIONS
    raise AttributeError(f"module 'fusekin' has no attribute {name!r}")
