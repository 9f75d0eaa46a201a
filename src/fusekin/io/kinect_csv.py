"""fusekin Kinect CSV, the native skeleton stream format (FORMATS sec. 2a): read and write.

One tracked body per file, one row per frame: ``time_s`` then, per joint in ``JointType`` order,
``<Joint>_x,<Joint>_y,<Joint>_z,<Joint>_state`` (101 columns), optional ``#`` comment lines before the
header. Dropped frames are absent rows.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from fusekin.errors import FormatError
from fusekin.io.common import (
    check_tracking_states,
    data_rows,
    enforce_increasing_time,
    implausible_as_missing,
    parse_block,
    read_text,
    reject_rows,
)
from fusekin.io.output_paths import atomic_output
from fusekin.models import kinect_model
from fusekin.recording import N_JOINTS, KinectRecording

FORMAT = "fusekin_csv"


def header_columns() -> list[str]:
    """The 101 column names, in order."""
    cols = ["time_s"]
    for j in kinect_model().joints:
        cols += [f"{j}_x", f"{j}_y", f"{j}_z", f"{j}_state"]
    return cols


def read_kinect_csv(path: str | Path) -> KinectRecording:
    """Read a fusekin Kinect CSV file (plain or gzip).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    KinectRecording
        ``t`` (N,) seconds on the sensor clock, ``joints`` (N, 25, 3) metres in camera space,
        ``state`` (N, 25). Rows whose time is repeated or goes backwards are dropped with a
        :class:`~fusekin.FormatWarning` (see :func:`fusekin.io.common.enforce_increasing_time`).

    Raises
    ------
    FormatError
        Empty file, no header, wrong header, wrong column count (including a truncated last row),
        non-numeric field, tracking state other than 0/1/2, no data rows.

    Examples
    --------
    Two frames written with :func:`write_kinect_csv` and read back:

    >>> import tempfile
    >>> from fusekin.recording import KinectRecording
    >>> rec = KinectRecording(t=np.array([0.0, 1 / 30]), joints=np.full((2, 25, 3), 0.5),
    ...                       state=np.full((2, 25), 2, dtype=np.int8))
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     back = read_kinect_csv(write_kinect_csv(Path(folder) / "kinect_left.csv", rec))
    >>> back.t.tolist(), back.joints.shape, back.state.dtype.name, int(back.state[0, 0])
    ([0.0, 0.033333], (2, 25, 3), 'int8', 2)
    """
    lines = read_text(path).splitlines()
    expected = header_columns()
    header = _header_line(lines, path, expected)
    data, line_no = _parse_rows(lines, path, expected, header + 1)
    t, joints, state = joint_table(data, path, line_no)
    reject_rows(~np.isfinite(t), path, line_no, "time_s is not a finite number")
    keep = enforce_increasing_time(t, path, lambda r: line_no[r])
    reject_rows(np.isinf(joints[keep]), path, [line_no[k] for k in keep], "infinite coordinate")
    bad = implausible_as_missing(joints, path, line_no)
    joints[bad], state[bad] = np.nan, 0                   # missing: NaN and NotTracked
    return KinectRecording(t=t[keep].copy(), joints=np.ascontiguousarray(joints[keep]),
                           state=state[keep].astype(np.int8), source=str(path), format=FORMAT)


def _parse_rows(lines: list[str], path, expected: list[str], start: int) -> tuple[np.ndarray, list[int]]:
    """The data rows from line index ``start`` parsed into (N, 101) floats, and their 1-based lines.

    A clean file (every data row 101 plain-number fields, none empty) is parsed by numpy's C reader,
    without a Python string per field (a 10-minute trial has 1.8 million: 1.5 s and 150 MB); anything
    else takes :func:`~fusekin.io.common.data_rows` and :func:`~fusekin.io.common.parse_block`, which
    give the same numbers (both parse correctly rounded) and name the line of what is wrong."""
    body, line_no, width = [], [], len(expected) - 1
    for i in range(start, len(lines)):
        ln = lines[i]
        if _not_data(ln):
            continue
        if ln.count(",") != width or not ln.isascii() or "_" in ln:
            break
        body.append(ln)
        line_no.append(i + 1)
    else:
        if body:
            try:
                return np.loadtxt(body, delimiter=",", comments=None, ndmin=2, dtype=float), line_no
            except ValueError:                  # an empty or odd field: the row loop names it
                pass
    rows, line_no = data_rows(lines, path, len(expected), _split, start=start, skip=_not_data,
                              empty="header but no data rows", keep_complete=True)
    return parse_block(rows, line_no, path, expected), line_no


def _split(line: str) -> list[str]:
    return line.split(",")


def _not_data(line: str) -> bool:
    return not line.strip() or line.lstrip().startswith("#")


def _header_line(lines: list[str], path, expected: list[str]) -> int:
    """0-based index of the header row (the first line that is not blank or a comment), checked."""
    hdr_line = next((i for i, ln in enumerate(lines) if not _not_data(ln)), None)
    if hdr_line is None:
        raise FormatError(path, "no header row (only comments)")
    header = [h.strip() for h in lines[hdr_line].split(",")]
    if header != expected:
        ncol = len(expected)
        if len(header) != ncol:
            raise FormatError(path, f"header has {len(header)} columns, expected {ncol} "
                              "(time_s + 25 joints x 4)", hdr_line + 1)
        bad = next(k for k in range(ncol) if header[k] != expected[k])
        raise FormatError(path, f"header column {bad + 1} is {header[bad]!r}, expected {expected[bad]!r}",
                          hdr_line + 1)
    return hdr_line


def joint_table(data: np.ndarray, path, line_no) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split parsed rows of the Kinect CSV layout (a first column, then ``x, y, z, state`` per joint in
    ``JointType`` order; also the LabanotationSuite layout) and check the tracking states.

    Parameters
    ----------
    data : ndarray, shape (N, 101)
    path : str or Path
    line_no : sequence of int, length N
        1-based file line of each row, for the error message.

    Returns
    -------
    first : ndarray, shape (N,)
        The first column (time, or ticks), unchecked.
    joints : ndarray, shape (N, 25, 3)
    state : ndarray, shape (N, 25)
        As parsed (floats), each 0, 1 or 2.

    Raises
    ------
    FormatError
        A tracking state other than 0, 1 or 2, naming its line and column.
    """
    block = data[:, 1:].reshape(-1, N_JOINTS, 4)
    check_tracking_states(block[:, :, 3], path, line_no, header_columns()[4::4])
    return data[:, 0], block[:, :, :3], block[:, :, 3]


def write_kinect_csv(path: str | Path, rec: KinectRecording, comments=(), precision: int | None = 6) -> Path:
    """Write a recording as fusekin Kinect CSV, atomically (``.gz`` suffix: gzip).

    Parameters
    ----------
    path : str or Path
    rec : KinectRecording
        ``t`` must be strictly increasing (the writer's guarantee to readers).
    comments : iterable of str
        Lines written before the header, each prefixed with ``# ``.
    precision : int or None
        Decimal places for coordinates and time (6 = micrometres and microseconds); ``None`` writes
        each float's shortest exact representation, so that reading back gives identical arrays.

    Returns
    -------
    Path
    """
    t = np.asarray(rec.t, dtype=float)
    if t.size > 1 and not np.all(np.diff(t) > 0):
        raise ValueError(f"{path}: time_s must be strictly increasing to be written")
    n = t.shape[0]
    block = np.empty((n, N_JOINTS, 4))
    block[:, :, :3] = rec.joints
    block[:, :, 3] = rec.state
    coords = np.concatenate([t[:, None], block.reshape(n, -1)], axis=1)
    state_cols = np.zeros(coords.shape[1], dtype=bool)
    state_cols[4::4] = True
    with atomic_output(path) as fh:
        for c in comments:
            fh.write(f"# {c}\n")
        fh.write(",".join(header_columns()) + "\n")
        if precision is None:
            for row in coords.tolist():
                fh.write(",".join(str(int(v)) if k % 4 == 0 and k else repr(v)
                                  for k, v in enumerate(row)).replace("nan", "NaN") + "\n")
        else:
            fmt = ",".join("%d" if s else f"%.{precision}f" for s in state_cols) + "\n"
            for row in coords:
                fh.write((fmt % tuple(row)).replace("nan", "NaN"))
    return Path(path)
