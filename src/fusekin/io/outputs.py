"""fusekin's output files (FORMATS sec. 7): ``fused.csv`` and ``angles.csv``, written atomically, and
their readers (for the tests, and for users' scripts)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from fusekin.errors import FormatError
from fusekin.io.common import parse_block, read_text
from fusekin.io.decimal_text import format_rows
from fusekin.io.output_paths import atomic_output
from fusekin.models import kinect_model


def fused_columns() -> list[str]:
    cols = ["time_s"]
    for j in kinect_model().joints:
        cols += [f"{j}_x", f"{j}_y", f"{j}_z", f"{j}_sd"]
    return cols


#: Rows formatted and written at a time: the text of a long trial is never held whole.
CHUNK_ROWS = 2048


def _write_table(path, header, n: int, rows_of, comments=(), precision=6):
    """Write a table of ``n`` rows whose rows ``i:j`` are ``rows_of(i, j)`` (j - i, C), a chunk at a time."""
    with atomic_output(path) as fh:
        for c in comments:
            fh.write(f"# {c}\n")
        fh.write(",".join(header) + "\n")
        for i in range(0, n, CHUNK_ROWS):
            fh.write(format_rows(rows_of(i, min(i + CHUNK_ROWS, n)), precision))
    return Path(path)


def write_fused_csv(path, t, joints, sd=None, comments=(), precision: int = 6) -> Path:
    """Write ``fused.csv``: ``time_s`` then ``<Joint>_x,_y,_z,_sd`` for the 25 joints.

    Parameters
    ----------
    t : ndarray, shape (K,)
        Reference-clock seconds.
    joints : ndarray, shape (K, 25, 3)
        Metres, lab space (or the first sensor's space without a reference). NaN -> empty field.
    sd : ndarray, shape (K, 25), optional
        1-sigma position uncertainty, metres; empty for methods without one.
    """
    t, joints = np.asarray(t, float), np.asarray(joints, float)
    sd = None if sd is None else np.asarray(sd, float)

    def rows_of(i, j):                  # one chunk's table: no copy of the whole session
        block = np.full((j - i, 25, 4), np.nan)
        block[:, :, :3] = joints[i:j]
        if sd is not None:
            block[:, :, 3] = sd[i:j]
        return np.concatenate([t[i:j, None], block.reshape(j - i, -1)], 1)

    return _write_table(path, fused_columns(), t.shape[0], rows_of, comments, precision)


def write_angles_csv(path, t, angles, columns, comments=(), precision: int = 4) -> Path:
    """Write ``angles.csv``: ``time_s`` then one column per ``<joint>:<method>:<axis>``, degrees.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Reference-clock seconds.
    angles : ndarray, shape (N, C)
        Degrees, in the order of ``columns``; NaN -> empty field.
    columns : list of str, length C
    """
    t = np.asarray(t, float)
    a = np.asarray(angles, float).reshape(t.shape[0], -1)
    if a.shape[1] != len(columns):
        raise ValueError(f"{len(columns)} column names for {a.shape[1]} angle columns")
    return _write_table(path, ["time_s", *columns], t.shape[0], lambda i, j: np.concatenate([t[i:j, None], a[i:j]], 1),
                        comments, precision)


def read_table(path) -> tuple[list[str], np.ndarray]:
    """Read a fusekin output CSV: header names and the (N, C) float array (empty fields NaN)."""
    lines = [ln for ln in read_text(path).splitlines() if ln.strip() and not ln.startswith("#")]
    if not lines:
        raise FormatError(path, "no header row")
    header = lines[0].split(",")
    rows, nums = [], []
    for i, ln in enumerate(lines[1:], 2):
        f = ln.split(",")
        if len(f) != len(header):
            raise FormatError(path, f"{len(f)} fields, expected {len(header)}", i)
        rows.append(f)
        nums.append(i)
    if not rows:
        return header, np.empty((0, len(header)))
    return header, parse_block(rows, nums, path, header)


# ------------------------------------------------------------- units, sequences, exports, kinds

FUSED_UNITS = ("units: time_s s; <Joint>_x, _y, _z m; <Joint>_sd m (1-sigma position uncertainty, "
               "empty without one); docs/formats.md")
ANGLES_UNITS = ("units: time_s s; angles deg, raw (no sign flips); columns <joint>:<method>:<axis> give the "
                "segment axis of the 1st, 2nd and 3rd rotation; docs/formats.md")
ANGLES_SD = ("sd: columns <joint>:<method>:<axis>_sd, after all the angle columns, are the 1-sigma uncertainty "
             "of that angle, deg (the fusion's joint covariance through the unscented transform); docs/formats.md")
SD_SUFFIX = "_sd"


def sequence_comment(joint_sequences: dict) -> str:
    """The Euler sequences of an ``angles.csv``, as one comment line.

    Parameters
    ----------
    joint_sequences : dict
        Joint -> (scipy sequence, its three axis names), e.g. ``{"knee_r": ("ZXY", ("xi", "eta", "zeta"))}``.

    Examples
    --------
    >>> sequence_comment({"knee_r": ("ZXY", ("xi", "eta", "zeta")), "hip_r": ("ZXY", ("xi", "eta", "zeta")),
    ...                   "shoulder_r": ("XZY", ("eta", "xi", "zeta"))})
    'euler: intrinsic, R_distal in R_proximal; ZXY (xi, eta, zeta): knee_r hip_r; XZY (eta, xi, zeta): shoulder_r'
    """
    groups: dict = {}
    for joint, (seq, axes) in joint_sequences.items():
        groups.setdefault((seq, tuple(axes)), []).append(joint)
    return "euler: intrinsic, R_distal in R_proximal; " + "; ".join(
        f"{seq} ({', '.join(axes)}): {' '.join(js)}" for (seq, axes), js in groups.items())


def export_kind(path) -> str:
    """``"c3d"``, ``"trc"`` or ``"csv"`` from an output path's suffix (anything else is CSV)."""
    suffix = Path(path).suffix.lower()
    return suffix[1:] if suffix in (".c3d", ".trc") else "csv"


def write_fused(path, t, joints, sd=None, comments=(), meta: dict | None = None) -> Path:
    """Write a fused skeleton to ``fused.csv``, a C3D or a TRC, chosen by the suffix of ``path``.

    Parameters
    ----------
    t : ndarray, shape (K,)
        s. joints : (K, 25, 3) m. sd : (K, 25) m, optional.
    comments : list of str
        CSV comment lines (``FUSED_UNITS`` is added); C3D: ``meta`` goes to ``FUSEKIN:*`` parameters.

    C3D: one point per joint (the Kinect joint names), mm, ``sd`` as analog channels ``<Joint>_sd`` in mm
    (:func:`fusekin.io.c3d.write_c3d`). TRC: one marker per joint, mm, no sd
    (:func:`fusekin.io.trc.write_trc`).
    """
    kind = export_kind(path)
    names = kinect_model().joints
    joints = np.asarray(joints, float)
    if kind == "csv":
        return write_fused_csv(path, t, joints, sd, [*comments, FUSED_UNITS])
    pts = {j: joints[:, k] for k, j in enumerate(names)}
    if kind == "trc":
        from fusekin.io.trc import write_trc
        return write_trc(path, t, pts)
    from fusekin.io.c3d import write_c3d
    sds = None if sd is None else {j: np.asarray(sd, float)[:, k] for k, j in enumerate(names)}
    return write_c3d(path, t, pts, sd=sds, meta={"content": "fused skeleton", **(meta or {})})


def write_angles(path, t, angles, columns, comments=(), sequences: dict | None = None,
                 meta: dict | None = None) -> Path:
    """Write joint angles to ``angles.csv`` or a C3D, chosen by the suffix of ``path``.

    Parameters
    ----------
    t : ndarray, shape (N,)
        s. angles : (N, C) deg, in the order of ``columns`` (``<joint>:<method>:<axis>``, three per
        joint and method).
    sequences : dict, optional
        Joint -> (sequence, axes), for the comment line :func:`sequence_comment` and the C3D parameter
        ``FUSEKIN:SEQUENCES``.

    CSV: ``_sd`` columns (after the angles) add the comment line ``ANGLES_SD``. C3D: the angles only (no
    ``_sd``), one angle point per joint and method, labelled ``<joint>_<method>`` (``knee_r_TP``: C3D tools
    read a colon as a subject prefix), components = the 1st, 2nd and 3rd rotation, listed in
    ``POINT:ANGLES``. TRC holds markers only and is refused.

    Raises
    ------
    FormatError
        A ``.trc`` path.
    """
    kind = export_kind(path)
    seq_line = [sequence_comment(sequences)] if sequences else []
    is_sd = [c.endswith(SD_SUFFIX) for c in columns]
    if kind == "csv":
        return write_angles_csv(path, t, angles, columns,
                                [*comments, ANGLES_UNITS, *seq_line, *([ANGLES_SD] if any(is_sd) else [])])
    if kind == "trc":
        raise FormatError(path, "a TRC file holds marker positions, not angles: write angles as .c3d or .csv")
    from fusekin.io.c3d import write_c3d
    # the C3D carries the angles only: an angle point has no place for its sd
    columns = [c for c, sd in zip(columns, is_sd) if not sd]
    a = np.asarray(angles, float)[:, [i for i, sd in enumerate(is_sd) if not sd]]
    labels = [c.rsplit(":", 1)[0].replace(":", "_") for c in columns[::3]]
    pts = {lab: a[:, 3 * i:3 * i + 3] for i, lab in enumerate(labels)}
    return write_c3d(path, t, {}, angles=pts, meta={"content": "joint angles", **(meta or {}),
                                                   **({"sequences": seq_line[0]} if seq_line else {})})


def output_kind(header: list[str]) -> str | None:
    """Which fusekin output a CSV header is: ``"fused"``, ``"angles"`` or None (neither)."""
    if header[:1] != ["time_s"]:
        return None
    if header == fused_columns():
        return "fused"
    if len(header) > 1 and all(c.count(":") == 2 for c in header[1:]):
        return "angles"
    return None


def sniff_output(path) -> str | None:
    """``"fused"`` or ``"angles"`` when ``path`` is one of fusekin's output CSVs, else None."""
    for ln in read_text(path).splitlines():
        if ln.strip() and not ln.startswith("#"):
            return output_kind(ln.strip().split(","))
    return None


def read_output(path) -> dict:
    """Read a ``fused.csv`` or ``angles.csv``: its comment lines, header and values.

    Returns
    -------
    dict
        ``kind`` ("fused" | "angles"), ``comments`` (list of str, without ``#``), ``columns`` (header
        without ``time_s``), ``t`` (N,) s, ``values`` (N, C) (m or deg; NaN where empty).

    Raises
    ------
    FormatError
        Neither output's header, or a malformed row.
    """
    header, data = read_table(path)
    kind = output_kind(header)
    if kind is None:
        raise FormatError(path, "not a fusekin fused.csv or angles.csv header")
    comments = [ln[1:].strip() for ln in read_text(path).splitlines() if ln.startswith("#")]
    return {"kind": kind, "comments": comments, "columns": header[1:], "t": data[:, 0], "values": data[:, 1:]}
