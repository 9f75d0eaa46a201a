"""``fusekin compare``: every trial of a cohort through every combination method (ukf, mean, select,
each single sensor) and every technique, against the marker reference; one report a researcher can
hand on (``index.html`` self-contained, ``summary.md``, every table as CSV).

The per-trial work (:func:`fusekin.compare.trial.score_trial`) runs through the batch engine
(:mod:`fusekin.batch`): in this process, on a local process pool, or on a Dask cluster, with the same
results. Each finished trial is cached in the report folder under its configuration's hash, so an
interrupted or extended run resumes (``resume=True``) without recomputing what it has.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from importlib import metadata
from pathlib import Path

from fusekin.batch import ITEM_ERRORS, open_executor, run_all
from fusekin.compare.sections import build_sections
from fusekin.compare.trial import TrialTask, jsonable, score_trials  # noqa: F401 (jsonable: public here)
from fusekin.errors import FormatError
from fusekin.io.output_paths import atomic_output
from fusekin.io.session import read_session
from fusekin.models import models_dir, scenarios_dir
from fusekin.report.html import write_report

DEFAULT_METHODS = ("ukf", "mean", "select", "single")
KNOWN_METHODS = ("ukf", "mean", "select", "single")
MARKER = "report.json"          # written last: a folder with it is a finished fusekin report


def check_methods(methods) -> list[str]:
    """The methods, duplicates dropped.

    Raises
    ------
    ValueError
        None given, or one that is not in :data:`KNOWN_METHODS`.
    """
    methods = list(dict.fromkeys(methods))
    bad = [m for m in methods if m not in KNOWN_METHODS]
    if bad or not methods:
        raise ValueError(f"unknown method(s) {', '.join(bad) or '(none)'}: expected some of "
                         f"{', '.join(KNOWN_METHODS)}")
    return methods


def _version() -> str:
    try:
        return metadata.version("fusekin")
    except metadata.PackageNotFoundError:
        return "unknown"


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def config(methods, filter_name: str, frame_calibration: str = "none") -> dict:
    """What a trial's result depends on besides its data: fusekin's version, the methods, the filter, the
    frame calibration (only when asked for, so that earlier configurations keep their hash) and every
    model file (by content hash)."""
    root = models_dir()
    cal = {} if frame_calibration == "none" else {"frame_calibration": frame_calibration}
    return {"fusekin": _version(), "methods": list(methods), "filter": filter_name, **cal,
            "models": {str(p.relative_to(root)): _sha(p.read_bytes()) for p in sorted(root.rglob("*.toml"))}}


def config_hash(cfg: dict) -> str:
    return _sha(json.dumps(cfg, sort_keys=True).encode())[:16]


def trial_key(session_dir: Path, trial) -> str:
    """A trial's cache key: the session manifest, the simulator's truth record where there is one, the
    trial id and its files' names and sizes (an assumption: a recording rewritten to the same size is
    not noticed; the manifest, the truth and the configuration are hashed in full)."""
    h = hashlib.sha256((session_dir / "session.toml").read_bytes())
    truth = session_dir / "truth" / "truth.json"
    if truth.is_file():
        h.update(truth.read_bytes())
    h.update(trial.id.encode())
    for name, p in sorted(trial.files.items()):
        h.update(f"{name}:{Path(p).name}:{Path(p).stat().st_size if Path(p).exists() else -1}".encode())
    return h.hexdigest()[:20]


def prepare_folder(out: Path, cfg_hash: str, resume: bool, overwrite: bool) -> None:
    """Refuse to mix runs: an existing, non-empty folder needs ``resume`` (same configuration only) or
    ``overwrite`` (a fusekin report folder, or one holding our cache, is emptied first).

    Raises
    ------
    FormatError
        The folder exists and neither is given, ``resume`` with another configuration, or ``overwrite``
        of a folder that is not a fusekin report.
    """
    if not out.exists() or not any(out.iterdir()):
        return
    if resume and overwrite:
        raise FormatError(out, "--resume and --overwrite exclude each other")
    ours = (out / MARKER).is_file() or (out / "cache").is_dir()
    if overwrite:
        if not ours:
            raise FormatError(out, "not a fusekin report folder; refusing to overwrite it")
        shutil.rmtree(out)
        return
    if not resume:
        raise FormatError(out, "exists; use --resume to reuse its finished trials or --overwrite to replace it")
    if (out / MARKER).is_file():
        old = json.loads((out / MARKER).read_text(encoding="utf-8")).get("config_hash")
        if old != cfg_hash:
            raise FormatError(out, f"was written with another configuration ({old}, now {cfg_hash}); "
                                   "use --overwrite or another folder")
    elif not ours:
        raise FormatError(out, "not a fusekin report folder; nothing to resume")


def _tasks(sessions, methods, filter_name, frame_calibration="none"):
    """Every trial of every session as a task, with its cache key. A session without a marker reference
    is refused: there is nothing to compare against."""
    tasks, keys = [], []
    for s in sessions:
        session = read_session(s)
        if session.reference is None:
            raise FormatError(Path(s) / "session.toml", "no marker reference: compare scores every method "
                                                        "against one")
        for tr in session.trials:
            tasks.append(TrialTask(str(Path(s)), tr.id, tuple(methods), filter_name, frame_calibration))
            keys.append(trial_key(Path(s), tr))
    return tasks, keys


def session_chunks(tasks, jobs: int) -> list[list[int]]:
    """The tasks' indices grouped by session, in order, as the batch's items: a worker scoring a whole
    session reads and aligns it once (a 50-trial session's alignment takes about as long as 20 of its
    trials, and every worker that scored one of its trials did it again). With fewer sessions than
    ``jobs`` some session must be shared anyway: each is then split into ``ceil(4 jobs / sessions)``
    parts, so that the workers (each aligning a session once, :func:`fusekin.compare.trial.session_run`)
    share its trials as they come free.

    >>> from fusekin.compare.trial import TrialTask
    >>> ts = [TrialTask("S1", str(i), ()) for i in range(10)] + [TrialTask("S2", "c", ())]
    >>> session_chunks(ts, 2), session_chunks(ts[:3], 1)
    ([[0, 1, 2, 3, 4, 5, 6, 7, 8, 9], [10]], [[0, 1, 2]])
    >>> session_chunks(ts[:10], 2)
    [[0, 1], [2, 3], [4, 5], [6, 7], [8, 9]]
    """
    by: dict = {}
    for i, t in enumerate(tasks):
        by.setdefault(t.session, []).append(i)
    jobs = max(int(jobs), 1)
    parts = 1 if len(by) >= jobs else -(-4 * jobs // max(len(by), 1))
    out = []
    for idx in by.values():
        size = -(-len(idx) // min(parts, len(idx)))
        out += [idx[j:j + size] for j in range(0, len(idx), size)]
    return out


def _run(tasks, keys, cache: Path, resume: bool, jobs: int, ex, progress):
    """Every task's result (from the cache where resumed) and the failures (session, trial, method, why),
    on the executor ``ex`` (:func:`fusekin.batch.open_executor`; None: in this process)."""
    results = [None] * len(tasks)
    if resume:
        for i, k in enumerate(keys):
            f = cache / f"{k}.json"
            if f.is_file():
                results[i] = json.loads(f.read_text(encoding="utf-8"))
    todo = [i for i, r in enumerate(results) if r is None]
    chunks = [[todo[j] for j in c] for c in session_chunks([tasks[i] for i in todo], jobs)]
    texts, failed = {}, {}

    def keep(c, res):
        for i, r in zip(chunks[c], res):
            if isinstance(r, str):                  # the trial failed (score_trials)
                failed[i] = r
                continue
            # score_trial's result is already plain (jsonable): one dumps per trial here, in the parent
            texts[i] = json.dumps(r)
            with atomic_output(cache / f"{keys[i]}.json") as fh:
                fh.write(texts[i])

    def tick(done, total):                          # progress in trials, not chunks
        if progress:
            progress(len(todo) if done == total else len(texts) + len(failed), len(todo))

    items = [[tasks[i] for i in c] for c in chunks]
    _, fails = run_all(score_trials, items, jobs=jobs, progress=tick, executor=ex, catch=ITEM_ERRORS,
                       on_result=keep)
    for f in fails:                                 # a whole chunk failed: each of its trials, with its error
        c = next(k for k, it in enumerate(items) if it is f.item)
        failed.update({i: f.error for i in chunks[c]})
    for i in todo:
        # the cached form, so that a fresh and a resumed run build the report from identical values
        results[i] = json.loads(texts.pop(i)) if i in texts else None
    failures = [(Path(tasks[i].session).name, tasks[i].trial, "*", failed[i]) for i in sorted(failed)]
    done = [r for r in results if r is not None]
    failures += [(Path(r["session"]).name, r["trial"], m, why) for r in done for m, why in r["failures"]]
    order = {(Path(t.session).name, t.trial): i for i, t in enumerate(tasks)}
    return done, sorted(failures, key=lambda f: (order.get(f[:2], 0), f[2]))


def provenance(command: str, cfg: dict, cfg_hash: str, sessions, origin: str | None) -> list[list[str]]:
    """The provenance table's rows: version, command, configuration, the model files and the sessions."""
    rows = [["fusekin", cfg["fusekin"]], ["command", command], ["configuration hash", cfg_hash],
            ["methods", ", ".join(cfg["methods"])], ["trajectory filter", cfg["filter"]]]
    if origin:
        rows.append(["sessions from", origin])
    rows += [[f"model {k}", f"sha256 {v[:16]}"] for k, v in cfg["models"].items()]
    rows += [[f"session {Path(s).name}", f"{'(temporary) ' if origin else ''}{s}; session.toml sha256 "
              f"{_sha((Path(s) / 'session.toml').read_bytes())[:16]}"] for s in sessions]
    return rows


def compare_cohort(sessions, out_dir, methods=DEFAULT_METHODS, jobs: int = 1, executor: str = "local",
                   resume: bool = False, overwrite: bool = False, progress=None, command: str = "fusekin compare",
                   filter_name: str = "wavelet", origin: str | None = None, figures: bool = True,
                   frame_calibration: str = "none") -> dict:
    """Compare the combination methods over a cohort and write the report.

    Parameters
    ----------
    sessions : sequence of path
        Session folders, each with a marker reference.
    out_dir : path
        The report folder (``index.html``, ``summary.md``, ``<table>.csv``, ``figures/``, ``cache/``).
    methods : sequence of str
        Of ``ukf``, ``mean``, ``select``, ``single`` (each Kinect alone).
    jobs : int
        Local worker processes (``executor="local"``).
    executor : str
        ``local`` or ``dask://HOST:PORT`` (:func:`fusekin.batch.open_executor`).
    resume, overwrite : bool
        What to do with an existing report folder (:func:`prepare_folder`).
    progress : callable(done, total), optional
        Over the trials still to compute.
    command : str
        The command line, for the provenance.
    origin : str, optional
        Where the sessions came from when they are temporary (the built-in cohort).
    figures : bool
        False leaves the figures out (the tables, the same either way, in a fraction of the time).
    frame_calibration : {"none", "mb", "neutral"}
        Also score each technique with its segment-frame calibration, as ``<technique>_<kind>`` beside
        the raw one in Table 1 (the headline stays the raw techniques').

    Returns
    -------
    dict
        ``results`` (per trial), ``failures`` (session, trial, method, why), ``files`` (written),
        ``sections`` (the report's), ``config_hash``.
    """
    methods = check_methods(methods)
    out = Path(out_dir)
    cfg = config(methods, filter_name, frame_calibration)
    h = config_hash(cfg)
    sessions = [Path(s) for s in sessions]
    tasks, keys = _tasks(sessions, methods, filter_name, frame_calibration)
    prepare_folder(out, h, resume, overwrite)
    with open_executor(executor, jobs) as ex:
        results, failures = _run(tasks, keys, out / "cache" / h, resume, jobs, ex, progress)
        expanded = list(dict.fromkeys(m for r in results for m in r["methods"]))
        # the curve figures (seconds each, one per movement) are drawn by the same workers, in parallel
        sections = build_sections(results, expanded, failures, provenance(command, cfg, h, sessions, origin),
                                  figures, render=map if ex is None else ex.map)
    files = write_report(out, "fusekin compare: fusion against selection and the plain average", sections)
    with atomic_output(out / MARKER) as fh:
        fh.write(json.dumps({"config_hash": h, "config": cfg, "trials": len(tasks), "failed": len(failures)},
                            indent=1, sort_keys=True) + "\n")
    return {"results": results, "failures": failures, "files": files + [out / MARKER], "sections": sections,
            "config_hash": h, "trials": len(tasks)}


def compare_quick(out_dir, scenario: str = "quick", **kw) -> dict:
    """:func:`compare_cohort` on the built-in cohort of ``scenario`` (``scenarios/quick.toml``), simulated
    into a temporary folder that is removed afterwards."""
    from fusekin.simulate.cohort import simulate_cohort

    check_methods(kw.get("methods", DEFAULT_METHODS))          # before minutes of simulation, not after
    with tempfile.TemporaryDirectory(prefix="fusekin-compare-") as tmp:
        paths = simulate_cohort(scenario, tmp)
        src = scenarios_dir() / f"{scenario}.toml"
        origin = (f"the built-in cohort scenarios/{scenario}.toml (sha256 {_sha(src.read_bytes())[:16]}), "
                  "simulated into a temporary folder" if src.is_file() else f"scenario {scenario}")
        return compare_cohort(paths, out_dir, origin=origin, **kw)
