"""Plain-text rendering of summaries for the terminal (their tables: :mod:`fusekin.report.tables`)."""
from __future__ import annotations

import numpy as np

from fusekin.models import kinect_model
from fusekin.report.tables import clock_table, gap_table, residual_table, state_table
from fusekin.skeleton import FLAG_PREDICTED


def format_file_summary(s: dict, indent: str = "") -> list[str]:
    out = [f"{indent}{s.get('path', '')}"]
    i2 = indent + "  "
    if s.get("unreadable"):
        out += [f"{i2}UNREADABLE: {p}" for p in s["problems"]]
        return out
    if "streams" in s:                      # an MCAP skeleton stream: one recording per sensor
        out.append(f"{i2}format mcap, sensors {', '.join(s['sensors'])}, poses into {s['space']} space, "
                   f"bone lengths {'given' if s['bone_lengths'] else 'absent'}; stream clock "
                   f"{s['stream_start_s']:.6f} .. {s['stream_end_s']:.6f} s")
        if s.get("source"):
            out.append(f"{i2}source: {s['source']}")
        for st in s["streams"]:
            out += format_file_summary(st, i2)
        return out
    if s.get("device") == "fusekin_output":
        return out + _format_output_summary(s, i2)
    out.append(f"{i2}format {s['format']}, device {s['device']}")
    rate = s.get("rate_hz")
    out.append(f"{i2}{s['frames']} frames" + (f", {rate:.3f} Hz measured" if rate else "")
               + (f" ({s['nominal_rate_hz']:g} Hz nominal)" if "nominal_rate_hz" in s else "")
               + f", duration {s['duration_s']:.3f} s, clock {s['clock_start_s']:.6f} .. {s['clock_end_s']:.6f} s")
    if s["device"] == "kinect_v2":
        out += state_table(s["states"], i2)
        if s.get("has_orientations"):
            out.append(f"{i2}carries SDK joint orientations")
    else:
        gapped = {k: v for k, v in s["gaps"].items() if v["missing_frames"]}
        out.append(f"{i2}{s['markers']} markers, {len(gapped)} with gaps")
        out += gap_table(gapped, i2 + "  ")
    for p in s.get("notes", []):
        out.append(f"{i2}note: {p}")
    for p in s.get("problems", []):
        out.append(f"{i2}problem: {p}")
    return out


def _format_output_summary(s: dict, i2: str) -> list[str]:
    """The lines of one of fusekin's own outputs (:func:`fusekin.summary.summarize_output`)."""
    rate = s.get("rate_hz")
    out = [f"{i2}format {s['format']} (a fusekin output)",
           f"{i2}{s['frames']} rows" + (f", {rate:.3f} Hz" if rate else "")
           + f", duration {s['duration_s']:.3f} s, time_s {s['clock_start_s']:.6f} .. {s['clock_end_s']:.6f} s"]
    if s["output"] == "fused":
        out.append(f"{i2}{s['joints_with_values']} of {s['joints']} joints with positions, "
                   f"{s['joints_with_sd']} with _sd")
    else:
        out.append(f"{i2}{s['columns']} angle columns: {len(s['joints'])} joints ({' '.join(s['joints'])}), "
                   f"methods {' '.join(s['methods'])}")
    out.append(f"{i2}{100 * s['empty_fraction']:.1f}% of the values empty")
    out += [f"{i2}# {c}" for c in s["comments"]]
    return out


def format_summary(s: dict) -> str:
    """Render the output of :func:`fusekin.summary.summarize_path` as text."""
    kind = s.get("kind")
    if kind == "file":
        return "\n".join(format_file_summary(s))
    if kind == "folder":
        lines = [f"folder {s['path']}: {len(s['files'])} recording(s)"]
        for f in s["files"]:
            lines += format_file_summary(f, "  ")
        if s["skipped"]:
            shown = ", ".join(s["skipped"][:5]) + (f", ... ({len(s['skipped']) - 5} more)" if len(s["skipped"]) > 5 else "")
            lines.append(f"  skipped {len(s['skipped'])} file(s) that are not recordings on their own "
                         f"(licences, checksums, UI-PRMD angle files read with their positions): {shown}")
        return "\n".join(lines)
    lines = [f"session {s['path']}: subject {s['subject']}, marker set {s['markerset']}",
             "  sensors: " + ", ".join(f"{n} ({v['kind']}, {v['format']})" for n, v in s["sensors"].items())]
    lines += [f"  problem: {p}" for p in s["problems"]]
    for tr in s["trials"]:
        lines.append(f"  trial {tr['id']} ({tr['movement']})")
        for f in tr["files"].values():
            lines += format_file_summary(f, "    ")
        lines += [f"    problem: {p}" for p in tr["problems"]]
    return "\n".join(lines)


ALIGN_GUIDE = (
    "How to read it. 'final fit' is the pose the outputs use: the RMS over the inlier joints of the fit "
    "over the synchronised movement trials, with each joint's systematic offset removed. The per-joint "
    "lines are the first, static registration of the raw Kinect joints to their marker equivalents, "
    "before the offsets are calibrated, with their own RMS: they are larger because a Kinect v2 joint "
    "sits centimetres from the anatomical centre (10-65 mm in the bundled simulated example, the hips "
    "the most). Rule of thumb (fusekin's, not a published threshold): a final fit under 20 mm is good, "
    "over 40 mm suspect (a wrong static trial, a sensor moved). Clock confidence (0-1) is the margin by "
    "which the best lag's correlation beats the best alternative: above 0.5 clear, 0.2-0.5 usable "
    "(repetitive movements give several near-equal peaks), below 0.2 check that trial's outputs; static "
    "trials have no motion to correlate and read 0.00 (their recordings are assumed to start together). "
    "More: docs/formats.md, section 'align'.")


def format_alignment(rep: dict) -> str:
    """Render :meth:`fusekin.pipeline.SessionAlignment.report` as text: per Kinect the final fit's RMS
    (what the outputs use) and the static registration's per-joint residuals with their own RMS, then
    the clocks (how to read them: :data:`ALIGN_GUIDE`, printed by ``fusekin align --help``)."""
    lines = [f"frame: {rep['frame']}"]
    for name, p in rep["poses"].items():
        res = list(p["residual_m"].values())
        static_rms = (sum(r * r for r in res) / len(res)) ** 0.5 if res else float("nan")
        lines.append(f"{name}: {p['source']}")
        lines.append(f"  final fit: RMS {1000 * p['rms_m']:.1f} mm over {len(p['joints'])} joints")
        lines.append(f"  static registration, per joint (RMS {1000 * static_rms:.1f} mm):")
        lines += residual_table(p["residual_m"], "    ")
    lines.append("clocks (t_ref = offset + rate * t_device):")
    lines += clock_table(rep["clocks"])
    lines.append("(how to read these numbers: fusekin align --help)")
    return "\n".join(lines)


def self_calibration_notes(info: dict) -> list[str]:
    """The fusion's estimates from the trial's own data (:func:`fusekin.fusion.selfcal.fuse_self_calibrated`),
    one line per sensor: the systematic error removed and the jitter measured per joint group (mm), and
    the sensor's noise multiplier (its share of the jitter). Nothing when the fusion did not estimate them."""
    rms, jit = info.get("systematic_rms_m"), info.get("jitter_sd_m")
    if not rms or not jit:
        return []
    km = kinect_model()
    scale = info.get("sd_scale")
    lines = []
    for i, k in enumerate(info.get("sensor_names", ())):
        def per_group(d):
            return ", ".join(f"{g} {1000 * float(d[g][i]):.1f}" for g in km.groups if np.isfinite(d[g][i]))
        share = ""
        if scale is not None:
            share = "; noise sd multiplier " + ", ".join(f"{g} {float(np.mean(scale[i][idx])):.2f}"
                                                         for g, idx in km.groups.items())
        lines.append(f"{k}: self-calibration: systematic error removed (RMS 3-D, mm) {per_group(rms)}; "
                     f"jitter measured (sd per axis, mm) {per_group(jit)}{share}")
    return lines


def trial_notes(alignment, trial, combined) -> list[str]:
    """What a trial's output left out or distrusted, one line each, for the ``#`` lines of
    ``fused.csv`` / ``angles.csv`` (FORMATS sec. 4: fusekin says what it skipped): Kinects that could
    not be synchronised, frames dropped, measurements gated, outputs with no measurement (predicted),
    and ``select``'s samples taken from another sensor.

    ``alignment`` is the session's :class:`fusekin.align.SessionAlignment`, ``trial`` its
    :class:`fusekin.io.session.Trial`, ``combined`` the trial's :class:`fusekin.skeleton.Skeleton`."""
    notes = [f"skipped: {why}" for key, why in alignment.skipped.items() if key.split(":")[0] == trial.id]
    info = combined.info
    names = info.get("sensor_names", ())
    for i, k in enumerate(names):
        notes.append(f"{k}: {int(info['frames'][i])} frames fused, {int(info['dropped_frames'][i])} dropped "
                     f"(no finite time), {int(info['gated'][i].sum())} measurements gated")
    notes += self_calibration_notes(info)
    if combined.flags is not None and len(combined.flags):
        n_pred = int((combined.flags & FLAG_PREDICTED).astype(bool).sum())
        if n_pred:
            notes.append(f"{n_pred} of {len(combined.flags)} outputs predicted (no measurement in their "
                         "interval; _sd grows)")
    if "fallback_samples" in info and int(np.sum(info["fallback_samples"])):
        km = kinect_model()
        fb = info["fallback_samples"]
        notes.append("select: samples taken from another Kinect where the chosen one had none: "
                     + ", ".join(f"{km.joints[j]} {int(n)}" for j, n in enumerate(fb) if n))
    return notes
