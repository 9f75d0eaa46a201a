"""What each ``fusekin`` command does: read the options the parser left, call the library, print the
results and return the exit status. No mathematics here: every computation is a library call."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from fusekin.errors import AlignmentError, FormatError

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def _cmd_inspect(args) -> int:
    from fusekin.report.text import format_summary
    from fusekin.summary import summarize_path

    s = summarize_path(args.path)
    text = json.dumps(s, indent=2) if args.json else format_summary(s)
    if args.quiet and not args.json:        # only what needs attention
        text = "\n".join(ln for ln in text.splitlines() if "problem:" in ln or "UNREADABLE" in ln)
    if text:
        print(text)
    return 0


def _read_session(path):
    """The session manifest; a folder without one gets a pointer to the guide, not only 'not found'."""
    from fusekin.io.session import read_session

    p = Path(path)
    if p.is_dir() and not (p / "session.toml").exists():
        raise FormatError(p / "session.toml", "file not found: a session folder needs a manifest (how to "
                          "write one: docs/bring-your-own-lab.md); for one recording use `fusekin fuse FILE` "
                          "or `fusekin inspect FOLDER`")
    return read_session(path)


def _check_fusion(session, fusion: str) -> None:
    """``single:SENSOR`` must name one of the session's Kinects: checked before any work starts."""
    if fusion.startswith("single:") and fusion[7:] not in session.kinects:
        raise FormatError(session.root / "session.toml", f"--fusion {fusion}: no Kinect {fusion[7:]!r} in this "
                          f"session; its Kinects: {', '.join(session.kinects)}")


def _trials(session, which: str | None):
    if which is None:
        raise FormatError(session.root / "session.toml", "name a trial with --trial ID, or --trial all; "
                          f"trials: {', '.join(t.id for t in session.trials)}")
    if which == "all":
        return list(session.trials)
    ids = [t.id for t in session.trials]
    if which not in ids:
        raise FormatError(session.root / "session.toml", f"no trial {which!r}; trials: {', '.join(ids)}")
    return [session.trial(which)]


def _out_for(out: str, trial_id: str, many: bool, suffix: str, ext: str = ".csv"):
    from fusekin.io.output_paths import check_output_path

    return check_output_path(out, folder=True) / f"{trial_id}_{suffix}{ext}" if many else Path(out)


def _cmd_simulate(args) -> int:
    from fusekin.progress import ProgressBar
    from fusekin.simulate.cohort import simulate_cohort

    from fusekin.io.output_paths import check_output_path

    check_output_path(args.out, folder=True)
    paths = simulate_cohort(args.scenario, args.out, subjects=args.subjects, seed=args.seed, jobs=args.jobs,
                            progress=ProgressBar("simulating subjects", enabled=False if args.quiet else None))
    for p in paths:
        _say(args, p)
    return 0


def _trial_error(trial_id: str, exc: Exception) -> str:
    """One line naming the trial once (the library's messages often name it already)."""
    msg = str(exc)
    return f"fusekin: error: {msg}" if f"trial {trial_id}" in msg else f"fusekin: error: trial {trial_id}: {msg}"


def _each_trial(args, suffix: str, compute, write, ext: str = ".csv") -> int:
    """Run ``compute(run, trial)`` then ``write(run, trial, result, path)`` for every requested trial of
    the session; a trial that fails is reported on one line and the others go on (exit 2 if any failed).
    The manifest, the trial ids and ``single:SENSOR`` are checked before the (slow) alignment."""
    from fusekin.pipeline import SessionRun
    from fusekin.progress import ProgressBar

    session = _read_session(args.session)
    trials = _trials(session, args.trial)
    _check_fusion(session, getattr(args, "fusion", ""))
    run = SessionRun(session)
    # started after the alignment, so that its time left is the trials' own
    progress = ProgressBar(f"{args.command}: trials", enabled=False if args.quiet else None)
    failed = 0
    many = len(trials) > 1 or args.trial == "all"
    ext = f".{args.format}" if many and getattr(args, "format", None) else ext
    for k, tr in enumerate(trials):
        try:
            result = compute(run, tr)
            write(run, tr, result, _out_for(args.out, tr.id, many, suffix, ext))
        except (FormatError, AlignmentError) as exc:
            print(_trial_error(tr.id, exc), file=sys.stderr)
            failed += 1
        # written: dropped before the next trial, with the trial's recordings (SessionRun.recs reads
        # them again if asked), so that --trial all holds one trial's arrays at a time
        result = None
        run.data.pop(tr.id, None)
        progress(k + 1, len(trials), failed=failed)
    return EXIT_BAD_INPUT if failed else 0


def _cmd_angles(args) -> int:
    import fusekin

    def write(run, tr, ang, path):
        _say(args, fusekin.write(ang, path))

    from fusekin.pipeline import check_frame_calibration

    check_frame_calibration(_read_session(args.session), args.frame_calibration)   # before the alignment
    return _each_trial(args, "angles", lambda run, tr: fusekin.trial_angles(
        run, tr, args.fusion, continuous=args.continuous, filter_name=args.filter,
        frame_calibration=args.frame_calibration, with_sd=not args.no_sd), write)


def _say(args, text) -> None:
    """A result line on stdout, unless --quiet."""
    if not args.quiet:
        print(text)


def _gated(info: dict) -> str:
    """The filter's rejected measurements, explained once, for the summary line."""
    gated = info.get("gated")
    if gated is None:
        return ""
    total = int(gated.sum() + info["updates"].sum()) if "updates" in info else None
    return (f" ({int(gated.sum())}" + (f" of {total}" if total is not None else "")
            + " joint measurements gated: rejected as outliers by the filter's chi-square test)")


def _cmd_fuse(args) -> int:
    import fusekin
    from fusekin.io.outputs import write_fused
    from fusekin.pipeline import fuse_file, is_recording_file

    if is_recording_file(args.session):
        src = Path(args.session)
        fused = fuse_file(src, args.fusion)
        write_fused(args.out, fused.t, fused.joints, fused.sd,
                    comments=[f"fusekin fuse: {src.name}, {fused.info.get('what', 'single sensor, ukf')}",
                              f"space: {fused.info.get('space', 'the sensor camera space')}; "
                              f"clock: {fused.info.get('clock', 'the sensor clock')}"])
        _say(args, f"{args.out}{_gated(fused.info)}")
        return 0

    def write(run, tr, fused, path):
        _say(args, f"{fusekin.write(fused, path)}{_gated(fused.info)}")

    return _each_trial(args, "fused", lambda run, tr: fusekin.fuse_trial(run, tr, args.fusion, args.filter),
                       write)


def _cmd_align(args) -> int:
    from fusekin.pipeline import read_and_align
    from fusekin.report.text import format_alignment

    rep = read_and_align(_read_session(args.session)).report()
    text = json.dumps(rep, indent=2) if args.json else format_alignment(rep)
    if args.quiet and not args.json:        # the headline only: each Kinect's final fit
        text = "\n".join(ln for ln in text.splitlines() if ln.startswith("  final fit"))
    print(text)
    return 0


def _cmd_validate(args) -> int:
    from fusekin.progress import ProgressBar
    from fusekin.validate import validate_cohort

    res = validate_cohort(args.sessions, args.out, fusions=args.fusion, jobs=args.jobs,
                          progress=ProgressBar("validating trials", enabled=False if args.quiet else None),
                          filter_name=args.filter, continuous=args.continuous,
                          frame_calibration=args.frame_calibration, with_sd=not args.no_sd)
    from fusekin.report.tables import primary_summary_markdown

    # a short summary (each movement's primary axis); every table is in the files (summary.md, table1_*)
    _say(args, f"Pearson r on each movement's primary axis, mean ± SD over {len(args.sessions)} session(s):\n"
               + primary_summary_markdown(res["aggregated"]))
    for s, t, f, m in res["failures"]:
        print(f"not validated: {s} {t} ({f}): {m}", file=sys.stderr)
    n_failed = len(res["failures"])
    _say(args, f"wrote {len(res['files'])} files to {args.out} (all tables: {Path(args.out) / 'summary.md'}, "
               "table1_<fusion>_<movement>.md)" + (f"; {n_failed} trial(s) failed" if n_failed else ""))
    return 1 if n_failed else 0


def _cmd_compare(args) -> int:
    from fusekin.compare import compare_cohort, compare_quick
    from fusekin.progress import ProgressBar

    kw = dict(methods=[m.strip() for m in args.methods.split(",") if m.strip()], jobs=args.jobs,
              executor=args.executor, resume=args.resume, overwrite=args.overwrite, filter_name=args.filter,
              frame_calibration=args.frame_calibration,
              progress=ProgressBar("comparing trials", enabled=not args.quiet and None),
              command=" ".join(["fusekin compare", *map(str, args.sessions), "-o", str(args.out), "--methods",
                                args.methods, "--filter", args.filter, "--jobs", str(args.jobs), "--executor",
                                args.executor] + ["--resume"] * args.resume + ["--overwrite"] * args.overwrite
                     + ["--frame-calibration", args.frame_calibration] * (args.frame_calibration != "none")))
    try:
        res = compare_cohort(args.sessions, args.out, **kw) if args.sessions else compare_quick(args.out, **kw)
    except ValueError as exc:                     # an unknown method or executor: a bad argument
        if isinstance(exc, (FormatError, AlignmentError)):
            raise
        print(f"fusekin: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for s, t, m, why in res["failures"]:
        print(f"failed: {s} {t} ({m}): {why}", file=sys.stderr)
    print(f"{Path(args.out) / 'index.html'}: {res['trials']} trials, {len(res['failures'])} failed")
    return 1 if res["failures"] else 0


def _cmd_export_mcap(args) -> int:
    from fusekin.realtime import export_trial_mcap

    def write(run, tr, _, path):
        _say(args, export_trial_mcap(run, tr, path, corrected=not args.raw))

    return _each_trial(args, "skeleton", lambda run, tr: None, write, ext=".mcap")


def _cmd_replay(args) -> int:
    from fusekin.io.outputs import write_fused_csv
    from fusekin.live import replay_live
    from fusekin.progress import StatusLine
    from fusekin.realtime import replay_mcap

    live = str(args.out).lower().endswith(".mcap")
    if not live and (args.technique or args.vertical):
        print("fusekin: error: --technique and --vertical choose the live angles of an .mcap --out; "
              f"{args.out} is a fused.csv, which has no angles", file=sys.stderr)
        return EXIT_BAD_INPUT
    args.technique = args.technique or "TP"
    status = StatusLine("replay", enabled=False if args.quiet else None)
    try:
        if live:
            lr = replay_live(args.mcap, args.out, method=args.technique, speed=args.speed, rate_hz=args.rate,
                             vertical=args.vertical, status=status)
            res = lr.replay
        else:
            res = replay_mcap(args.mcap, speed=args.speed, rate_hz=args.rate, status=status)
    finally:
        status.close()
    s = res.latency_summary()
    if live:
        what = (f"{s['outputs']} ticks (fused skeleton, {args.technique} angles at "
                f"{lr.summary()['angle_median_us']:.0f} us per tick, 3-D scene)")
    else:
        write_fused_csv(args.out, res.skeleton.t, res.skeleton.joints, res.skeleton.sd, comments=[
            f"fusekin replay: {args.mcap}, online filter (no smoother), {args.rate:g} Hz",
            f"sensors: {', '.join(res.fuser.sensors)}; clock: the stream's"])
        what = f"{s['outputs']} outputs"
    _say(args, f"{args.out}: {what} from {s['frames']} frames; per frame median {s['median_us']:.0f} us, "
          f"p99 {s['p99_us']:.0f} us, max {s['max_us']:.0f} us; {s['realtime_factor']:.0f}x faster than real "
          f"time; {int(res.fuser.gated.sum())} measurements gated"
          + (f"; joint offsets removed online for {', '.join(res.fuser.correct)}" if res.fuser.correct else "")
          + (f"; fell behind the {args.speed:g}x schedule by up to {1000 * s['behind_s']:.1f} ms"
             if args.speed is not None else ""))
    return 0


def _cmd_study_uiprmd(args) -> int:
    from fusekin.progress import ProgressBar
    from fusekin.studies.uiprmd import study

    try:
        md = study(args.path, out=args.out, include_incorrect=args.include_incorrect,
                   frame_calibration=args.frame_calibration,
                   progress=ProgressBar("scoring UI-PRMD episodes", enabled=False if args.quiet else None))
    except FileNotFoundError as exc:            # no UI-PRMD folders there: a bad argument, not a bug
        print(f"fusekin: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(md if args.out is None else args.out)     # the path even with --quiet (its tests rely on it)
    return 0
