"""Shared plumbing for the readers and writers: gzip-transparent text input, the row loop of the text
tables (field counts, line numbers), number parsing that names the file and line on failure, the
checks every reader applies to the numbers (non-finite rows, tracking states, marker gaps, header
keys, marker names), the time-order policy, and atomic output.

A reader is its format's specifics (header, separator, layout) on top of these."""
from __future__ import annotations

import gzip
import itertools
import os
import stat
import warnings
import zlib
from pathlib import Path

import numpy as np

from fusekin.errors import FormatError, FormatWarning

GZIP_MAGIC = b"\x1f\x8b"

# Bounds on every time, span, rate and count that a file or the command line may ask for. Each is
# far beyond any real recording and small enough that a wrong value cannot make fusekin hang or ask
# for memory out of proportion to the data (a +1e6 s jump in one stamp asked for a 50 GiB output
# grid). Named here, with the reason, so that the readers, the CLI and docs/guarantees.md agree.
LIMITS = {
    # |t| of any stamp, s: 1e10 s (317 years) holds a Unix time; beyond it a float64 stamp cannot
    # resolve a 1 kHz tick (the ulp of 1e16 is 2 s) and ticks stop advancing.
    "max_abs_time_s": 1e10,
    # first-to-last stamp of one recording or stream, s: a lab trial lasts minutes; 1 h of 30 Hz
    # output is 108,000 ticks (a few hundred MB with the filter's covariances).
    "max_span_s": 3600.0,
    # any sampling or output rate, Hz: the Kinect gives 30 Hz, marker systems up to a few kHz.
    "max_rate_hz": 10_000.0,
    # output ticks of one replay or fuse (span x rate), whatever the two are.
    "max_output_ticks": 4_000_000,
    # |coordinate|, m: no lab is a kilometre wide; a larger value is a corrupt field (1e308 in one row
    # broke every trial's alignment) and is read as missing, with a warning.
    "max_abs_coordinate_m": 1000.0,
    # the frames of a C3D file ezc3d is allowed to allocate for (16-bit header counts and beyond).
    "max_c3d_frames": 2_000_000,
    # characters of a trial id (it becomes a file name: most file systems allow 255 bytes).
    "max_id_chars": 100,
}


def read_bytes(path: str | Path) -> bytes:
    """Whole file contents, decompressed when it is gzip (detected by its magic bytes, not its name).

    Raises
    ------
    FormatError
        Missing, empty, or corrupt gzip file.
    """
    path = check_input_file(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise FormatError(path, "file not found") from None
    except IsADirectoryError:
        raise FormatError(path, "is a folder, expected a file") from None
    except OSError as exc:
        raise FormatError(path, f"cannot read: {exc.strerror}") from None
    if raw[:2] == GZIP_MAGIC:
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError, zlib.error) as exc:
            raise FormatError(path, f"corrupt gzip data ({exc})") from None
    if not raw.strip():
        raise FormatError(path, "empty file")
    return raw


def check_input_file(path: str | Path) -> Path:
    """Refuse, before opening it, an input that is not a regular file: a FIFO or a device would block
    or never end, a dangling symlink is named as such, a NUL or an over-long name is a bad path.

    Raises
    ------
    FormatError
    """
    path = Path(path)
    if "\x00" in str(path):
        raise FormatError(str(path).replace("\x00", "\\0"), "path holds a NUL character")
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FormatError(path, "dangling symlink (its target does not exist)" if os.path.islink(path)
                          else "file not found") from None
    except OSError as exc:
        raise FormatError(path, f"cannot read: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise FormatError(path, "is a folder, expected a file")
    if not stat.S_ISREG(st.st_mode):
        raise FormatError(path, "is not a regular file (a FIFO, socket or device): not read")
    return path


def read_text(path: str | Path) -> str:
    """Whole file as text (UTF-8, falling back to Latin-1 for old exports), gzip-transparent."""
    raw = read_bytes(path)
    if b"\x00" in raw:
        raise FormatError(path, "binary data where text was expected")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def parse_floats(fields, path, line: int, what: str = "field") -> np.ndarray:
    """Parse text fields as floats; empty fields and any spelling of NaN become NaN.

    Parameters
    ----------
    fields : sequence of str
    path : str or Path
        For the error message.
    line : int
        1-based line number, for the error message.

    Raises
    ------
    FormatError
        On the first field that is not a number, naming its column (1-based).
    """
    out = np.empty(len(fields), dtype=float)
    for i, f in enumerate(fields):
        s = f.strip()
        if not s:
            out[i] = np.nan
            continue
        try:
            if not _plain_number_text(s):
                raise ValueError(s)
            out[i] = float(s)
        except ValueError:
            raise FormatError(path, f"{what} {i + 1} is not a number: {s[:40]!r}", line) from None
    return out


def parse_block(rows, line_no, path, columns=None) -> np.ndarray:
    """Parse equal-length rows of text fields into a float array, fast when the file is clean.

    Parameters
    ----------
    rows : list of list of str, all of the same length
    line_no : list of int
        1-based file line of each row, for error messages.
    path : str or Path
    columns : sequence of str, optional
        Column names, so that an error names the column rather than its number.

    Returns
    -------
    ndarray, shape (len(rows), len(rows[0]))
        Empty fields and any spelling of NaN are NaN.

    Raises
    ------
    FormatError
        Naming the line and column of the first non-numeric field.
    """
    try:
        if all(_plain_number_text(",".join(r)) for r in rows):
            # float() of every field, as numpy's str -> float cast does (same values, bit for bit), at a
            # third of its cost: no array of strings in between
            if not rows or len({len(r) for r in rows}) > 1:
                return np.array(rows, dtype=str).astype(float)
            flat = itertools.chain.from_iterable(rows)
            return np.fromiter(map(float, flat), float, len(rows) * len(rows[0])).reshape(len(rows), -1)
    except ValueError:
        pass
    out = np.empty((len(rows), len(rows[0])))
    for r, fields in enumerate(rows):
        try:
            out[r] = parse_floats(fields, path, line_no[r], what="column")
        except FormatError as exc:
            if columns is None:
                raise
            col = int(exc.reason.split()[1]) - 1
            raise FormatError(path, f"column {columns[col]!r} is not a number: "
                              f"{fields[col].strip()[:40]!r}", line_no[r]) from None
    return out


def _plain_number_text(text: str) -> bool:
    """Whether ``text`` holds only what a number in a data file is written with: ASCII and no ``_``.

    Python's ``float`` (and numpy's) also read ``1_000`` and full-width or Arabic-Indic digits; a
    data file that holds them was not written by a recorder, so they are refused, not guessed."""
    return text.isascii() and "_" not in text


def _is_blank(line: str) -> bool:
    return not line.strip()


def data_rows(lines: list[str], path, width: int, split, start: int = 0, skip=_is_blank, layout: str = "",
              note_truncation: bool = True, empty: str | None = "no data rows", keep_complete: bool = False):
    """The data rows of a text table: every line from ``start`` that ``skip`` does not pass over, split
    into its fields and checked to hold exactly ``width`` of them.

    Parameters
    ----------
    lines : list of str
        The whole file, one entry a line.
    path : str or Path
        For the error messages.
    width : int
        Fields a data row must have.
    split : callable
        ``split(line) -> list of str``: the format's separator and its tolerance of trailing
        separators.
    start : int
        0-based index of the first line that may hold data (after the header).
    skip : callable
        ``skip(line) -> bool``: lines that are not data (blank by default; comments, separator-only
        rows).
    layout : str
        Appended to the field-count message, to say what a row holds.
    note_truncation : bool
        Call a too-short last row (no non-blank line after it) a truncated last row.
    empty : str or None
        The message when no row is found; None: the caller decides (an empty list is returned).
    keep_complete : bool
        A too-short last row (a file cut mid-row) is dropped with one :class:`FormatWarning` naming
        the file and the line, and the complete rows before it are kept (as the C3D reader keeps the
        complete frames), instead of refusing the file.

    Returns
    -------
    rows : list of list of str
    line_no : list of int
        1-based file line of each row, for :func:`parse_block` and later messages.

    Raises
    ------
    FormatError
        Naming the line of the first row with the wrong number of fields, or ``empty``.
    """
    last = max((i for i, ln in enumerate(lines) if ln.strip()), default=-1)
    rows, line_no = [], []
    for i in range(start, len(lines)):
        if skip(lines[i]):
            continue
        fields = split(lines[i])
        if len(fields) != width:
            cut = i == last and len(fields) < width
            if cut and keep_complete and rows:
                warnings.warn(f"{path}:{i + 1}: truncated last row ({len(fields)} of {width} fields) dropped; "
                              f"reading the {len(rows)} complete rows", FormatWarning, stacklevel=3)
                break
            what = "truncated last row: " if note_truncation and cut else ""
            raise FormatError(path, f"{what}{len(fields)} fields, expected {width}{layout}", i + 1)
        rows.append(fields)
        line_no.append(i + 1)
    if not rows and empty is not None:
        raise FormatError(path, empty)
    return rows, line_no


def reject_rows(bad: np.ndarray, path, line_no, message: str) -> None:
    """Raise ``message`` at the line of the first row (axis 0) where ``bad`` holds anywhere.

    Parameters
    ----------
    bad : ndarray of bool, shape (N, ...)
    path : str or Path
    line_no : sequence of int, length N
        1-based file line of each row.

    Raises
    ------
    FormatError
    """
    if bad.any():
        raise FormatError(path, message, int(line_no[int(np.argwhere(bad)[0][0])]))


def check_tracking_states(state: np.ndarray, path, line_no, names) -> None:
    """Refuse a Kinect TrackingState other than 0 (NotTracked), 1 (Inferred) or 2 (Tracked).

    Parameters
    ----------
    state : ndarray, shape (N, J)
        The states as parsed (floats).
    path : str or Path
    line_no : sequence of int, length N
        1-based file line of each row.
    names : sequence of str, length J
        What each column is called in the message.

    Raises
    ------
    FormatError
        Naming the line, the column and the value of the first invalid state.
    """
    ok = np.isin(state, (0.0, 1.0, 2.0))
    if not ok.all():
        r, j = np.argwhere(~ok)[0]
        raise FormatError(path, f"{names[j]} is {state[r, j]:g}, expected 0, 1 or 2", int(line_no[r]))


def implausible_as_missing(xyz: np.ndarray, path, line_no=None) -> np.ndarray:
    """Samples with a finite coordinate beyond ``LIMITS["max_abs_coordinate_m"]``: a corrupt field,
    read as missing, with one :class:`FormatWarning` naming the file, the count and the first line.

    Parameters
    ----------
    xyz : ndarray, shape (N, M, 3)
        Coordinates, m.
    path : str or Path
    line_no : sequence of int, length N, optional
        1-based file line of each row (else the row number is named).

    Returns
    -------
    ndarray of bool, shape (N, M)
        True where the sample is implausible (the caller sets it missing).
    """
    with np.errstate(invalid="ignore"):
        bad = (np.abs(xyz) > LIMITS["max_abs_coordinate_m"]).any(axis=-1)
    if bad.any():
        r = int(np.argwhere(bad)[0][0])
        where = f"line {line_no[r]}" if line_no is not None else f"row {r + 1}"
        warnings.warn(f"{path}: {int(bad.sum())} sample(s) with a coordinate beyond "
                      f"{LIMITS['max_abs_coordinate_m']:g} m read as missing (first at {where})",
                      FormatWarning, stacklevel=3)
    return bad


def check_times(t: np.ndarray, path, what: str = "time") -> None:
    """Refuse stamps beyond ``LIMITS["max_abs_time_s"]`` or a span beyond ``LIMITS["max_span_s"]``.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Finite stamps, s (NaN ignored).

    Raises
    ------
    FormatError
        Naming the file, the value or the span and the bound.
    """
    t = np.asarray(t, dtype=float)
    t = t[np.isfinite(t)]
    if not t.size:
        return
    lo, hi = float(t.min()), float(t.max())
    if max(abs(lo), abs(hi)) > LIMITS["max_abs_time_s"]:
        raise FormatError(path, f"{what} {hi if abs(hi) > abs(lo) else lo:.6g} s is beyond "
                                f"+-{LIMITS['max_abs_time_s']:.0e} s (a corrupt stamp?)")
    if hi - lo > LIMITS["max_span_s"]:
        raise FormatError(path, f"{what} spans {hi - lo:.6g} s ({lo:.6g} to {hi:.6g}), more than the "
                                f"{LIMITS['max_span_s']:g} s fusekin reads as one recording (a clock jump? "
                                "split the recording)")


def missing_samples(xyz: np.ndarray, zero_is_missing: bool = True) -> np.ndarray:
    """Marker samples that are gaps: any coordinate NaN, or (the marker systems' own convention for a
    gap) exactly (0, 0, 0).

    Parameters
    ----------
    xyz : ndarray, shape (N, M, 3)
        Coordinates in the file's units (before scaling, so that no tiny value rounds to zero).
    zero_is_missing : bool
        Whether (0, 0, 0) marks a gap in this format.

    Returns
    -------
    ndarray of bool, shape (N, M)
    """
    bad = np.isnan(xyz).any(axis=-1)
    return (bad | np.all(xyz == 0.0, axis=-1)) if zero_is_missing else bad


def require_keys(meta: dict, keys, path, line: int | None = None, hint: str = "") -> None:
    """Refuse a header that lacks one of ``keys`` (header keys are looked up by name, never by position).

    Raises
    ------
    FormatError
        ``header key <k> is missing<hint>`` for the first absent key.
    """
    for k in keys:
        if k not in meta:
            raise FormatError(path, f"header key {k} is missing{hint}", line)


def marker_columns(names) -> list[str]:
    """Column names ``<marker> X``, ``<marker> Y``, ``<marker> Z`` of a marker table, in order."""
    return [f"{m} {a}" for m in names for a in "XYZ"]


def check_unique_names(names: tuple, path, line: int | None) -> None:
    """Refuse a marker listed twice.

    Raises
    ------
    FormatError
    """
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise FormatError(path, f"marker {dup!r} listed twice", line)


def enforce_increasing_time(t: np.ndarray, path, line_of_row=None) -> np.ndarray:
    """Indices of the rows kept under fusekin's time-order policy.

    Policy: a step back of more than ``CLOCK_JUMP_FRAMES`` (3) median frame periods is a clock jump
    and raises :class:`FormatError` naming the line, the times and the jump. Otherwise a frame whose
    timestamp is not strictly greater than the last kept frame's (a repeated stamp, or a step backwards)
    is dropped, and one :class:`FormatWarning` names the file, the count
    and the first offending line. Keeping the earlier frame means a stray out-of-order frame cannot
    reorder the stream, and downstream code can rely on strictly increasing time.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Timestamps in file order (NaN stamps are dropped too).
    path : str or Path
    line_of_row : callable, optional
        Maps a row index to its 1-based line number in the file, for the warning.

    Returns
    -------
    keep : ndarray of int, shape (K,)
    """
    t = np.asarray(t, dtype=float)
    if t.size and np.all(np.diff(t) > 0) and np.all(np.isfinite(t)):
        return np.arange(t.size)
    _refuse_clock_jump(t, path, line_of_row)
    keep = []
    last = -np.inf
    for i, v in enumerate(t):
        if np.isfinite(v) and v > last:
            keep.append(i)
            last = v
    bad = sorted(set(range(t.size)) - set(keep))
    if bad:
        where = f"line {line_of_row(bad[0])}" if line_of_row else f"row {bad[0] + 1}"
        warnings.warn(
            f"{path}: {len(bad)} frame(s) with repeated, backward or missing timestamps dropped "
            f"(first at {where}); policy: keep the first frame, drop any not later than it",
            FormatWarning, stacklevel=3)
    return np.asarray(keep, dtype=int)


CLOCK_JUMP_FRAMES = 3.0


def _refuse_clock_jump(t: np.ndarray, path, line_of_row) -> None:
    """Raise FormatError at the first step back in time longer than ``CLOCK_JUMP_FRAMES`` median frame
    periods after which the stream goes on from the earlier time (the frame and the next
    ``CLOCK_JUMP_FRAMES`` all lie before the step; a step among the last frames is dropped as a stray): that is a clock that jumped (a reset, a resynchronisation), and
    dropping the frames after it would leave seconds of the recording on the wrong time. A single
    frame with a stray stamp, followed by frames on the old clock, is not a jump: the policy drops it."""
    fin = t[np.isfinite(t)]
    d = np.diff(fin)
    if d.size == 0 or not (d > 0).any():
        return
    limit = CLOCK_JUMP_FRAMES * float(np.median(d[d > 0]))
    k = int(CLOCK_JUMP_FRAMES)
    back = [b for b in np.flatnonzero(d < -limit) if b + 2 + k <= fin.size and np.all(fin[b + 1:b + 2 + k] < fin[b])]
    if back:
        i = int(np.flatnonzero(np.isfinite(t))[back[0] + 1])
        where = f"line {line_of_row(i)}" if line_of_row else f"row {i + 1}"
        raise FormatError(path, f"time_s jumps back {-d[back[0]]:.3f} s at {where} (from {fin[back[0]]:.3f} to "
                          f"{fin[back[0] + 1]:.3f} s): the clock jumped; more than {CLOCK_JUMP_FRAMES:g} frame "
                          "periods back is not jitter, so the recording is refused (split it at that line)",
                          line=line_of_row(i) if line_of_row else i + 1)
