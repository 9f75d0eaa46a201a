"""Progress of long commands, on stderr: a bar on a terminal; in a log (not a terminal) a plain line
every few seconds with done, failed and time left, so that a batch job's log shows it is alive."""
from __future__ import annotations

import sys
import time

LOG_INTERVAL_S = 5.0


class ProgressBar:
    """Callable ``progress(done, total, failed=0)``.

    On a terminal it draws ``label [#####.....] done/total  eta``; otherwise it writes a line such as
    ``label: 3/10 done, 1 failed, 12 s elapsed, about 28 s left`` at most every ``interval_s`` seconds,
    and at the end; a job that ends within ``interval_s`` writes nothing.

    Parameters
    ----------
    label : str
    stream : file object, default sys.stderr
    enabled : bool, optional
        False: silent (``--quiet``). True: draw the bar whatever the stream. Default (None): the bar on
        a terminal, the periodic lines otherwise.
    width : int
        Bar width, characters.
    interval_s : float
        Seconds between two log lines (not a terminal).

    Examples
    --------
    >>> import io
    >>> log = io.StringIO()
    >>> p = ProgressBar("trials", stream=log, interval_s=0.0)      # a line per call
    >>> p(1, 2); p(2, 2, failed=1)
    >>> [ln.split(",")[:2] for ln in log.getvalue().splitlines()]
    [['trials: 1/2 done', ' 0 failed'], ['trials: 2/2 done', ' 1 failed']]
    """

    def __init__(self, label: str, stream=None, enabled: bool | None = None, width: int = 30,
                 interval_s: float = LOG_INTERVAL_S):
        self.label = label
        self.stream = stream or sys.stderr
        tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = enabled is not False
        self.bar = tty if enabled is None else bool(enabled)
        self.width = width
        self.interval_s = interval_s
        self.t0 = time.monotonic()
        self._last_line = -float("inf")

    def __call__(self, done: int, total: int, failed: int = 0) -> None:
        if not self.enabled or total <= 0:
            return
        frac = min(max(done / total, 0.0), 1.0)
        elapsed = time.monotonic() - self.t0
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        if self.bar:
            fill = int(round(frac * self.width))
            tail = f" eta {eta:5.0f} s" if done < total and frac > 0 else f" {elapsed:5.1f} s"
            fails = f" ({failed} failed)" if failed else ""
            self.stream.write(f"\r{self.label} [{'#' * fill}{'.' * (self.width - fill)}] {done}/{total}{fails}{tail}")
            if done >= total:
                self.stream.write("\n")
        else:
            now = time.monotonic()
            # a job shorter than one interval stays silent (its summary says enough); then a line per
            # interval, and the last one
            if elapsed < self.interval_s or (done < total and now - self._last_line < self.interval_s):
                return
            self._last_line = now
            left = f", about {eta:.0f} s left" if done < total and frac > 0 else ""
            self.stream.write(f"{self.label}: {done}/{total} done, {failed} failed, {elapsed:.0f} s elapsed{left}\n")
        self.stream.flush()


class StatusLine:
    """Callable ``status(frames_in, outputs, lag_s, latency_s)``: the live status of a stream replay.

    On a terminal it rewrites one line, at most every ``interval_s`` seconds, such as
    ``replay: 1200 frames in, 600 out, lag 33 ms, latency p50 310 us p99 540 us``; otherwise (a log, a
    pipe) it writes nothing: the command's final summary line says enough there. :meth:`close` ends
    the line.

    Parameters
    ----------
    label : str
    stream : file object, default sys.stderr
    enabled : bool, optional
        False: silent (``--quiet``). True: draw whatever the stream. Default (None): on a terminal only.
    interval_s : float
        Seconds between two redraws (a percentile over all latencies so far is not free).

    Examples
    --------
    >>> import io
    >>> term = io.StringIO()
    >>> s = StatusLine("replay", stream=term, enabled=True, interval_s=0.0)
    >>> s(3, 1, 0.0333, [100e-6, 200e-6, 300e-6]); s.close()
    >>> term.getvalue().replace("\\x1b[K", "").strip()       # \\x1b[K: clear to the end of the line
    'replay: 3 frames in, 1 out, lag 33 ms, latency p50 200 us p99 298 us'
    >>> quiet = io.StringIO(); StatusLine("replay", stream=quiet)(3, 1, 0.0, [1e-4]); quiet.getvalue()
    ''
    """

    def __init__(self, label: str, stream=None, enabled: bool | None = None, interval_s: float = 0.25):
        import numpy as np

        self._percentile = np.percentile
        self.label = label
        self.stream = stream or sys.stderr
        tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = tty if enabled is None else bool(enabled)
        self.interval_s = interval_s
        self._last = -float("inf")
        self._drawn = False

    def __call__(self, frames_in: int, outputs: int, lag_s: float, latency_s) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < self.interval_s or not len(latency_s):
            return
        self._last = now
        p50, p99 = (float(v) * 1e6 for v in self._percentile(latency_s, [50, 99]))
        self.stream.write(f"\r{self.label}: {frames_in} frames in, {outputs} out, lag {lag_s * 1e3:.0f} ms, "
                          f"latency p50 {p50:.0f} us p99 {p99:.0f} us\x1b[K")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        """End the status line (a newline after the last redraw, if any)."""
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False
