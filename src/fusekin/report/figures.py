"""Figures: mean ± SD orientation curves per movement (the study's Figures 12-13), with each method's
±2 sd angle-uncertainty band where it has one."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from fusekin.io.output_paths import atomic_output

TECHNIQUE_COLOURS = {"TP": "tab:blue", "HH": "tab:orange", "EB": "tab:green", "SP": "tab:red",
                     "SF": "tab:purple", "PM": "tab:brown", "SDK": "tab:pink"}


def mean_sd(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NaN-aware mean and SD over axis 0 of (S, 101) curves; SD is 0 for a single curve."""
    curves = np.asarray(curves, dtype=float)
    with np.errstate(invalid="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            m = np.nanmean(curves, axis=0)
            sd = np.nanstd(curves, axis=0, ddof=1) if curves.shape[0] > 1 else np.zeros_like(m)
    return m, sd


#: Legend label of the angle-uncertainty band.
SD_BAND_LABEL = "±2 sd (angle uncertainty)"


def rms_sd(sd_curves: np.ndarray) -> np.ndarray:
    """The root mean square over axis 0 of (S, 101) per-trial sd curves (NaN-aware): the typical
    single-trial uncertainty at each point of the movement."""
    sd = np.asarray(sd_curves, dtype=float)
    with np.errstate(invalid="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.sqrt(np.nanmean(sd ** 2, axis=0))


def plot_curves(curves: dict, title: str, path: str | Path, ylabel: str = "angle (deg)",
                sd: dict | None = None) -> Path:
    """Write a PNG with one panel per technique: the marker-based curve (grey band) beside it.

    Parameters
    ----------
    curves : dict of str -> ndarray, shape (S, 101)
        Per method (``"MB"`` plus any of TP HH EB SP SF PM SDK) the time-normalised curves of S subjects
        (or trials), degrees, 0-100 % of the movement. The filled band is the mean ± SD over them.
    title : str
        Figure title (e.g. ``"knee_flexion: knee_r xi"``).
    path : str or Path
        Output PNG, written atomically.
    sd : dict of str -> ndarray, shape (S, 101), optional
        Per method the time-normalised 1-sigma angle uncertainty of the same curves, degrees: drawn as a
        hatched band mean ± 2 :func:`rms_sd` (:data:`SD_BAND_LABEL` in the legend), where a method has one.
    """
    fig = curves_figure(curves, title, ylabel, sd)
    import matplotlib.pyplot as plt

    path = Path(path)
    with atomic_output(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=90)
    plt.close(fig)
    return path


def curves_figure(curves: dict, title: str, ylabel: str = "angle (deg)", sd: dict | None = None):
    """The matplotlib figure of :func:`plot_curves` (same arguments), not yet saved or closed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in curves if m != "MB"]
    unc = sd or {}
    ncols = min(3, max(1, len(methods)))
    nrows = max(1, int(np.ceil(len(methods) / ncols)))
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.2 * nrows), sharex=True, sharey=True,
                             squeeze=False)
    x = np.linspace(0, 100, next(iter(curves.values())).shape[-1])
    mb_m, mb_sd = mean_sd(curves["MB"]) if "MB" in curves else (None, None)
    for ax, method in zip(axes.flat, methods):
        if mb_m is not None:
            ax.fill_between(x, mb_m - mb_sd, mb_m + mb_sd, color="0.8", lw=0)
            ax.plot(x, mb_m, color="0.4", lw=1.5, label="MB")
        m, sd = mean_sd(curves[method])
        col = TECHNIQUE_COLOURS.get(method, "tab:cyan")
        ax.fill_between(x, m - sd, m + sd, color=col, alpha=0.25, lw=0)
        ax.plot(x, m, color=col, lw=1.5, label=method)
        if method in unc:
            band = 2.0 * rms_sd(unc[method])
            ax.fill_between(x, m - band, m + band, facecolor="none", edgecolor=col, hatch="////", lw=0.0,
                            alpha=0.6, label=SD_BAND_LABEL)
        ax.set_title(method)
        ax.legend(loc="best", fontsize=8, frameon=False)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(methods):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("movement (%)")
    for ax in axes[:, 0]:
        ax.set_ylabel(ylabel)
    fig.suptitle(title)
    fig.tight_layout()
    return fig
