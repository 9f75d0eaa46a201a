"""Fixed-point decimal text of float tables, vectorised: the bytes that ``"%.{d}f" % v`` gives for every
value, NaN as an empty field, a whole block of rows in a few array passes instead of one Python
formatting call per value (a 10-minute fused trial has 1.8 million values: 0.7 s at about 0.4 us each).

How it stays exact. ``%.{d}f`` rounds the value's exact binary expansion to ``d`` decimals. The scaled
value ``y = v * 10**d`` computed in float64 is within half an ulp of the exact one, and for
``|y| < 2**40`` that is below 6.2e-5; so wherever the fraction of ``y`` lies more than 1e-3 from one
half, ``rint(y)`` is the correctly rounded integer, and its digits are written by integer arithmetic.
Values near a tie (about 0.2 % of random values), beyond the bound, infinite or very large are
formatted by Python itself, one by one.
"""
from __future__ import annotations

import numpy as np

_TIE_MARGIN = 1e-3
_MAX_SCALED = 2.0 ** 40


def format_rows(data: np.ndarray, decimals: int) -> str:
    """Rows of ``data`` as comma-separated fixed-point text, one line each (``"\\n"``-terminated).

    Parameters
    ----------
    data : ndarray, shape (N, C)
        Any floats; NaN gives an empty field.
    decimals : int
        Digits after the point, 0 to 9.

    Returns
    -------
    str
        Exactly ``"".join((",".join(["%.{d}f"] * C) + "\\n") % tuple(row)).replace("nan", "")`` over the
        rows (the writer this replaces).

    Examples
    --------
    >>> format_rows(np.array([[0.5, -1e-9, np.nan], [2.0000005, 1234.5678905, -0.0]]), 6)
    '0.500000,-0.000000,\\n2.000001,1234.567890,-0.000000\\n'
    """
    if not 0 <= decimals <= 9:
        raise ValueError(f"decimals must be 0 to 9, got {decimals}")
    x = np.asarray(data, dtype=float)
    n, c = x.shape
    if n == 0:
        return ""
    scale = 10.0 ** decimals
    with np.errstate(invalid="ignore", over="ignore"):
        y = x * scale
        frac = np.abs(y - np.trunc(y))
        fast = (np.abs(y) < _MAX_SCALED) & (np.abs(frac - 0.5) > _TIE_MARGIN)
    q = np.abs(np.rint(np.where(fast, y, 0.0))).astype(np.int64)
    ip, fp = np.divmod(q, 10 ** decimals)
    fp = fp.astype(np.int32)                            # < 10**9: 32-bit division is twice as fast
    ip = ip.astype(np.int32) if ip.max() < 2 ** 31 else ip
    n_int = len(str(int(ip.max())))                     # integer digits of the widest value
    nint = np.ones(ip.shape, np.int64)                  # each value's own
    for k in range(1, n_int):
        nint += ip >= 10 ** k
    slow = ~fast & ~np.isnan(x)
    slow_text = {ij: (f"%.{decimals}f" % x[ij]).encode() for ij in zip(*np.nonzero(slow))}
    frac_w = decimals + 1 if decimals else 0
    width = max([1 + n_int + frac_w] + [len(t) for t in slow_text.values()]) + 1
    slot = np.zeros((n, c, width), np.uint8)            # right-aligned fields, zero = no character
    end = width - 1
    point = end - frac_w
    if decimals:
        slot[:, :, point + 1:end] = _digits(fp, decimals)
        slot[:, :, point] = ord(".")
    slot[:, :, point - n_int:point] = _digits(ip, n_int)
    slot[:, :, point - n_int:point][np.arange(n_int) < (n_int - nint)[..., None]] = 0     # leading zeros
    slot[~fast] = 0                                     # empty (NaN) and Python-formatted fields
    r, col = np.nonzero(fast & np.signbit(x))
    slot[r, col, point - 1 - nint[r, col]] = ord("-")
    for (i, j), t in slow_text.items():
        slot[i, j, end - len(t):end] = np.frombuffer(t, np.uint8)
    slot[:, :, end] = ord(",")
    slot[:, -1, end] = ord("\n")
    flat = slot.ravel()
    return flat[flat != 0].tobytes().decode("ascii")


#: The ASCII digits of 0 to 999, three each (zero-padded).
_THREE = np.frombuffer("".join(f"{i:03d}" for i in range(1000)).encode(), np.uint8).reshape(1000, 3)


def _digits(v: np.ndarray, k: int) -> np.ndarray:
    """The ``k`` last decimal digits of non-negative integers (...), zero-padded, as ASCII (..., k)."""
    out = np.empty(v.shape + (k,), np.uint8)
    pos = k
    while pos > 0:
        g = min(3, pos)
        v, rem = np.divmod(v, 1000)
        out[..., pos - g:pos] = _THREE[rem][..., 3 - g:]
        pos -= g
    return out
