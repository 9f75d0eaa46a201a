"""The ``fusekin`` command line: one small function per command (``_add_<command>``) on shared parent
parsers, the argument types that check every choice and bound before any work starts, and the help
texts."""
from __future__ import annotations

import argparse

from fusekin import __version__
from fusekin.cli.commands import (EXIT_BAD_INPUT, _cmd_align, _cmd_angles, _cmd_compare, _cmd_export_mcap,
                                 _cmd_fuse, _cmd_inspect, _cmd_replay, _cmd_simulate, _cmd_study_uiprmd,
                                 _cmd_validate)
from fusekin.pipeline import FILTERS, FUSIONS, TECHNIQUES, is_fusion
from fusekin.report.text import ALIGN_GUIDE


# Bounds on the numbers the command line takes (the file bounds are fusekin.io.common.LIMITS):
# (low, high, why).
ARG_BOUNDS = {
    "rate": (1e-3, 1e4, "output rate, Hz: the Kinect gives 30 Hz"),
    "speed": (1e-3, 1e6, "replay pace: below 1/1000 of real time a replay would sleep for days"),
    "subjects": (1, 100_000, "subjects to simulate"),
    "seed": (0, 2**32 - 1, "a numpy seed is a non-negative integer"),
    "jobs": (1, 256, "worker processes"),
}


DOCS = "docs/formats.md (files), docs/bring-your-own-lab.md (your own recordings), docs/tutorial.py"


def _bounded(name: str, kind=float):
    """An argparse type: a number of ``kind`` within :data:`ARG_BOUNDS` [name]."""
    lo, hi, why = ARG_BOUNDS[name]

    def parse(text: str):
        try:                                # ASCII and no '_': int() and float() also take '1_000', '٣'
            v = kind(text) if text.isascii() and "_" not in text else None
        except ValueError:
            v = None
        if v is None:
            raise argparse.ArgumentTypeError(f"not {'an integer' if kind is int else 'a number'}: {text!r}")
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be between {lo:g} and {hi:g} ({why}), got {text}")
        return v

    parse.__name__ = name
    return parse


FILTER_HELP = ("trajectory filter for markers and for the Kinects under select/single (ukf uses its "
               "smoother): wavelet (the study's Daubechies denoising, default), butterworth "
               "(zero-lag low-pass, 6 Hz), none")


FUSION_HELP = ("how the Kinects are combined: ukf (fusekin's filter), mean (the frame-by-frame average of "
               "the single sensors), select (the study's per-joint selection, needs the marker reference), "
               "or single:SENSOR (one Kinect of the session)")



def _fusion(text: str) -> str:
    """An argparse type: one fusion name, checked before any work starts (exit 2, the choices listed)."""
    if is_fusion(text):
        return text
    raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {', '.join(FUSIONS)})")


def _fusions(text: str) -> list[str]:
    """An argparse type: a comma-separated list of fusion names, each checked."""
    names = [_fusion(t.strip()) for t in text.split(",")]
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"a fusion named twice in {text!r}")
    return names


def _angles_out(text: str) -> str:
    """An argparse type: an angles output path; a TRC holds markers, not angles (refused before work)."""
    if text.lower().endswith(".trc"):
        raise argparse.ArgumentTypeError(f"{text}: a TRC file holds marker positions, not angles "
                                         "(write .csv or .c3d)")
    return text


OUT_HELP = ("output file: .csv (docs/formats.md sec. 7), .c3d or .trc{}; a folder with --trial all "
            "(then --format chooses the files' kind)")


def _options() -> argparse.ArgumentParser:
    """A parent parser: options that a command takes (argparse copies them, in order, into it)."""
    return argparse.ArgumentParser(add_help=False)


def _shared_options() -> argparse.Namespace:
    """The options several commands share, each defined once."""
    shared = argparse.Namespace(session=_options(), trial=_options(), filter=_options(), quiet=_options(),
                                framecal=_options())
    shared.framecal.add_argument("--frame-calibration", default="none", choices=("none", "mb", "neutral"),
                                 help="segment-frame calibration from the static trial, shown beside the raw "
                                      "techniques as <technique>_<kind>: mb (against the markers' static "
                                      "frames; needs them), neutral (the static pose as the neutral pose); "
                                      "both also build the upper arm and thigh from the limb plane (TP). "
                                      "Default none: the study's frames")
    shared.session.add_argument("session", help="session folder (with session.toml: docs/bring-your-own-lab.md)")
    shared.trial.add_argument("--trial", help="trial id (a missing or wrong one lists the session's trials), or "
                                              "'all' (then --out is a folder of <trial>_<kind>.<ext> files)")
    shared.filter.add_argument("--filter", default="wavelet", choices=FILTERS, help=FILTER_HELP)
    shared.quiet.add_argument("--quiet", action="store_true",
                              help="no progress and no summary on stdout (results still go to the files; "
                                   "errors still to stderr)")
    return shared


def _command(sub, name: str, func, parents, **text) -> argparse.ArgumentParser:
    """A command from its option parents (in the order its help lists them) and its help texts."""
    sp = sub.add_parser(name, parents=parents, **text)
    sp.set_defaults(func=func)
    return sp


def _add_inspect(sub, shared) -> None:
    own = _options()
    own.add_argument("path", help="a file, a session folder (with session.toml), or a folder of recordings")
    own.add_argument("--json", action="store_true", help="print the summary as JSON instead of text")
    _command(sub, "inspect", _cmd_inspect, [own, shared.quiet],
             help="summarise a recording, a session folder or a folder of recordings",
             description="Read a file (fusekin Kinect CSV, NTU .skeleton, LabanotationSuite CSV, UI-PRMD, "
                         "QTM TSV, C3D, TRC, MCAP; gzip accepted), one of fusekin's own outputs (fused.csv, "
                         "angles.csv), or a session folder and report its format, devices, frames, rate, "
                         "duration, clock span, tracking-state fractions per joint group, marker gaps per "
                         "marker, and any problems found. --quiet prints only the problems. Formats: "
                         "docs/formats.md.")


def _add_simulate(sub, shared) -> None:
    own = _options()
    own.add_argument("scenario", help="a scenario TOML file, or a bundled name: " + ", ".join(_scenarios())
                     + ", stress/NAME (scenarios/stress/)")
    own.add_argument("-o", "--out", required=True, help="output folder (created)")
    own.add_argument("--subjects", type=_bounded("subjects", int), help="simulate only the first N subjects of the cohort")
    own.add_argument("--seed", type=_bounded("seed", int), help="override the scenario's seed")
    own.add_argument("--jobs", type=_bounded("jobs", int), default=1, help="worker processes (default 1)")
    _command(sub, "simulate", _cmd_simulate, [own, shared.quiet],
             help="simulate dual-Kinect + Qualisys sessions (with ground truth) from a scenario",
             description="Write one session folder per simulated subject (session.toml, static and movement "
                         "trials as fusekin Kinect CSV and QTM TSV, and truth/ with the ground truth), exactly "
                         "as a lab would record them. Deterministic for a given seed, whatever --jobs.")


def _scenarios() -> list[str]:
    """The bundled scenario names (``scenarios/*.toml``), for the help text."""
    from fusekin.models import scenarios_dir

    try:
        return sorted(p.stem for p in scenarios_dir().glob("*.toml"))
    except FileNotFoundError:
        return ["default", "quick", "wide", "sensor_specific"]


def _add_angles(sub, shared) -> None:
    own = _options()
    own.add_argument("--fusion", "--method", dest="fusion", type=_fusion, default="select", metavar="FUSION",
                     help=FUSION_HELP + " (default: select; --method is the same option)")
    own.add_argument("--continuous", action="store_true",
                     help="continuity-preserving tangents for the axis-only techniques (no branch jumps)")
    own.add_argument("--out", required=True, type=_angles_out, help=OUT_HELP.format(" (not for angles)")
                     .replace(", .c3d or .trc (not for angles)", " or .c3d (angle points, docs/formats.md)"))
    own.add_argument("--format", choices=("csv", "c3d"), help="with --trial all: the kind of file per trial "
                                                              "(default csv)")
    own.add_argument("--no-sd", action="store_true",
                     help="leave out the <joint>:<method>:<axis>_sd columns (each technique angle's 1-sigma "
                          "uncertainty, deg; computing them takes a few seconds per trial)")
    _command(sub, "angles", _cmd_angles, [shared.session, shared.trial, own, shared.filter, shared.framecal,
                                          shared.quiet],
             help="joint angles of the marker reference and the six techniques (angles.csv)",
             description="Align the session's Kinects (static trial), combine them, build segment frames with "
                         "the six orthogonalisation techniques (TP HH EB SP SF PM) and the marker-based "
                         "reference (MB), and write angles.csv (docs/formats.md sec. 7) on the reference clock.")


def _add_fuse(sub, shared) -> None:
    own = _options()
    own.add_argument("session", help="session folder (with session.toml), or a single Kinect recording "
                                     "(filtered, gated and smoothed in its own camera space)")
    own.add_argument("--trial", help="trial id (a missing or wrong one lists the session's trials), or 'all' "
                                     "(then --out is a folder of <trial>_fused.<ext>); sessions only")
    own.add_argument("--fusion", "--method", dest="fusion", type=_fusion, default="ukf", metavar="FUSION",
                     help=FUSION_HELP + " (default: ukf; --method is the same option)")
    own.add_argument("--out", required=True, help=OUT_HELP.format(" (C3D: joints as points in mm, sd as "
                                                                  "analog channels; TRC: joints as markers)"))
    own.add_argument("--format", choices=("csv", "c3d", "trc"), help="with --trial all: the kind of file per "
                                                                     "trial (default csv)")
    _command(sub, "fuse", _cmd_fuse, [own, shared.filter, shared.quiet],
             help="fused skeleton in lab space on the reference clock (fused.csv)",
             description="Align the session's Kinects and combine them into one 30 Hz skeleton in lab space on "
                         "the reference clock, written as fused.csv (docs/formats.md sec. 7) (with the filter's 1-sigma "
                         "uncertainty for ukf).")


def _add_align(sub, shared) -> None:
    own = _options()
    own.add_argument("--json", action="store_true", help="print the report as JSON")
    _command(sub, "align", _cmd_align, [shared.session, own, shared.quiet], epilog=ALIGN_GUIDE,
             help="each Kinect's pose in the lab and clock per trial, with residuals",
             description="Register each Kinect to the marker-based joint centres of the static trial (or to the "
                         "first Kinect without a reference), refine over the synchronised movement trials, and "
                         "report poses, registration residuals, and each trial's clock offset and confidence.")


def _add_export_mcap(sub, shared) -> None:
    own = _options()
    own.add_argument("--out", required=True, help="output .mcap file (a folder with --trial all)")
    own.add_argument("--raw", action="store_true",
                     help="the joints as the sensors reported them, with the session's joint-offset "
                          "calibration in the stream's record for the online fuser to remove frame by frame "
                          "(default: the joints written already corrected)")
    _command(sub, "export-mcap", _cmd_export_mcap, [shared.session, shared.trial, own, shared.quiet],
             help="a session trial as the MCAP skeleton stream a live recording gives",
             description="Write a trial's Kinect frames as one MCAP file (one JSON channel per sensor, log times "
                         "on the trial's reference clock through the session's clock alignment, the sensors' "
                         "poses and bone lengths in a calibration record), for `fusekin replay`.")


def _add_replay(sub, shared) -> None:
    own = _options()
    own.add_argument("mcap", help="an MCAP skeleton stream")
    own.add_argument("--out", required=True, help="output fused.csv, or an .mcap file: the live output (fused "
                                                  "skeleton, joint angles, a Foxglove 3-D scene per tick; "
                                                  "docs/formats.md sec. 5a)")
    own.add_argument("--speed", type=_bounded("speed"), default=None,
                     help="replay pace relative to real time (default: as fast as possible)")
    own.add_argument("--rate", type=_bounded("rate"), default=30.0, help="output rate, Hz (default 30)")
    _add_live_options(own)
    _command(sub, "replay", _cmd_replay, [own, shared.quiet],
             help="real-time mode: the online filter on a replayed MCAP skeleton stream",
             description="Feed an MCAP skeleton stream (from `fusekin export-mcap`) frame by frame, in arrival "
                         "order, through the online fusion filter (no smoother), and write its output ticks as "
                         "fused.csv, or with --out OUT.mcap the fused skeleton, every tick's joint angles and a "
                         "3-D scene Foxglove draws; a status line on a terminal, the per-frame latency at the "
                         "end. --speed paces the replay (1 = real time).")


def _add_live_options(own) -> None:
    """The live angles of ``replay --out OUT.mcap``."""
    own.add_argument("--technique", choices=TECHNIQUES, default=None,
                     help="segment-frame technique of the live angles (.mcap output; default TP)")
    own.add_argument("--vertical", choices=("x", "y", "z"), default=None,
                     help="the stream's vertical axis, where the axis-only techniques' switch points fall "
                          "(default z for a lab-space stream, y for a camera-space one)")


def _add_validate(sub, shared) -> None:
    own = _options()
    own.add_argument("sessions", nargs="+", help="session folders")
    own.add_argument("--out", required=True, help="output folder")
    own.add_argument("--fusion", "--method", dest="fusion", type=_fusions, default=["select"], metavar="FUSIONS",
                     help="comma-separated fusions (ukf, mean, select, single:SENSOR), one set of tables each "
                          "(default: select; e.g. select,ukf for the comparison; --method is the same option)")
    own.add_argument("--jobs", type=_bounded("jobs", int), default=1, help="sessions validated in parallel (default 1)")
    own.add_argument("--continuous", action="store_true",
                     help="continuity-preserving tangents for the axis-only techniques (no branch jumps)")
    own.add_argument("--no-sd", action="store_true",
                     help="curve figures without the angle-uncertainty band (about twice as fast; the tables "
                          "are the same)")
    _command(sub, "validate", _cmd_validate, [own, shared.filter, shared.framecal, shared.quiet],
             help="the study's Table 1 (Pearson r, RMSE) per movement, and curve figures",
             description="For every trial of every session: angles of each technique and of the marker "
                         "reference, time-normalised over the detected movement; Pearson r and RMSE per joint, "
                         "technique and axis; mean over repetitions, then mean ± SD over subjects. Writes Table 1 "
                         "per movement (CSV and Markdown), per-trial records, and mean ± SD curve figures (PNG). "
                         "Exit 1 when a trial failed (the count in the last line); a session without a marker "
                         "reference is refused (exit 2).")


def _add_compare(sub, shared) -> None:
    own = _options()
    own.add_argument("sessions", nargs="*", help="session folders (default: simulate the built-in quick cohort, "
                                                 "scenarios/quick.toml, into a temporary folder)")
    own.add_argument("-o", "--out", default="reports/compare", help="report folder (default reports/compare)")
    own.add_argument("--methods", default="ukf,mean,select,single",
                     help="comma-separated combination methods: ukf, mean (the average of the single sensors), "
                          "select (the study's), single (each Kinect alone); default all four")
    own.add_argument("--jobs", type=_bounded("jobs", int), default=1, help="local worker processes (default 1)")
    own.add_argument("--executor", default="local",
                     help="local (this machine, --jobs processes) or dask://HOST:PORT (a Dask distributed "
                          "scheduler; needs the extra fusekin[dask])")
    own.add_argument("--resume", action="store_true",
                     help="reuse the finished trials of an existing report folder of the same configuration")
    own.add_argument("--overwrite", action="store_true", help="replace an existing report folder")
    _command(sub, "compare", _cmd_compare, [own, shared.filter, shared.framecal, shared.quiet],
             help="the fusion-vs-selection report: every method, technique and trial against the markers",
             description="Run every trial through every combination method (ukf, mean, select, each single "
                         "Kinect) and every technique against the marker reference, and write a report folder: "
                         "index.html (self-contained), summary.md and every table as CSV. Exit 1 when a trial "
                         "failed (listed in the report), 2 on bad input.")


def _add_study(sub, shared) -> None:
    sp = sub.add_parser(
        "study", help="a published comparison on a public data set (uiprmd: UI-PRMD, Kinect v2 vs Vicon)",
        description="Reproduce a study on a public data set and print its tables (the README's). "
                    "uiprmd: UI-PRMD (Vakanski et al. 2018), one Kinect v2 against Vicon Plug-in Gait.")
    sp.set_defaults(func=lambda args: _print_help(sp))
    studies = sp.add_subparsers(dest="study", metavar="STUDY")
    own = _options()
    own.add_argument("path", help="the UI-PRMD folder, or a folder holding it as ui_prmd/ "
                                  "(e.g. ../shared/data/real)")
    own.add_argument("--out", help="write the Markdown to this file instead of printing it (then the path "
                                   "is printed)")
    own.add_argument("--include-incorrect", action="store_true",
                     help="score the incorrect repetitions too (as episodes eNN_inc)")
    own.add_argument("--frame-calibration", default="none", choices=("none", "neutral"),
                     help="neutral: also each technique calibrated on the episode's first still frames (the "
                          "neutral pose; UI-PRMD has no static trial), with limb-plane frames, beside the raw one")
    _command(studies, "uiprmd", _cmd_study_uiprmd, [own, shared.quiet],
             help="UI-PRMD: the six techniques on the Kinect v2 against Vicon joint angles",
             description="For every UI-PRMD episode on disk: joint angles of the six techniques on the Kinect "
                         "joints and of the Vicon Plug-in Gait markers (Harrington hips, chord knees, ankles "
                         "and elbows), each time-normalised over its own episode; Pearson r on each active "
                         "joint's primary axis, mean ± SD over episodes, pooled per joint kind and per "
                         "movement (the README's table).")


def _print_help(parser) -> int:
    parser.print_help()
    return EXIT_BAD_INPUT


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fusekin",
        description="Fuse two Kinect v2 skeleton streams and validate segment orientations against a "
                    "marker-based reference (Qualisys). The example in examples/session_S01 is simulated.",
        epilog="Documentation: " + DOCS + ". Bad input files and bad options give a one-line error and "
               "exit status 2.")
    p.add_argument("--version", action="version", version=f"fusekin {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    shared = _shared_options()
    for add in (_add_inspect, _add_simulate, _add_angles, _add_fuse, _add_align, _add_export_mcap,
                _add_replay, _add_validate, _add_compare, _add_study):
        add(sub, shared)
    return p
