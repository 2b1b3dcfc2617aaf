"""The report's HTML page: one self-contained file (figures embedded as data URIs), readable when mailed.

Order: the session and its conditions; how every number is defined; the trials' conditions and
status (degraded ones marked); every method's rates per trial; the pooled numbers; the session's
figures; each trial's figures. Nothing on the page refers to another file.
"""

from __future__ import annotations

import base64
import datetime as dt
import html
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from rig.report.pooled import Pooled
from rig.report.series import METHODS
from rig.report.trials import TrialEntry, fmt

if TYPE_CHECKING:
    from rig.archive import Session
    from rig.score import ScoreConfig


@dataclass
class Figure:
    """One PNG: its file name, where it goes on the page, what it shows."""

    name: str
    section: str
    """``session`` or a trial's name."""
    caption: str
    png: bytes


_CSS = """body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1250px;padding:0 1em;color:#222;line-height:1.4}
table{border-collapse:collapse;margin:0.6em 0 1.2em;font-size:0.86em}th,td{border:1px solid #bbb;padding:3px 7px;text-align:right;vertical-align:top}
th{background:#eee}th[colspan]{text-align:center}td.text,th.text{text-align:left}img{max-width:100%;border:1px solid #ddd;margin:0.3em 0}
figure{margin:1em 0}figcaption{font-size:0.9em;color:#444;max-width:1100px}
dl.header{display:grid;grid-template-columns:max-content auto;gap:2px 1em}dt{font-weight:bold}dd{margin:0}
dl.defs dt{margin-top:0.5em}dl.defs dd{margin-left:1.5em;max-width:1100px}
tr.degraded td{background:#fde8e8}.badge{display:inline-block;padding:0 0.4em;border-radius:3px;font-size:0.85em;font-weight:bold}
.badge.degraded{background:#c62828;color:#fff}.badge.complete{background:#2e7d32;color:#fff}
.badge.other{background:#757575;color:#fff}.note{color:#a40;text-align:left}.best{font-weight:bold}
h2{border-bottom:1px solid #ccc;padding-bottom:0.15em;margin-top:1.6em}section.trial{margin-top:1.5em}"""

UNIT_SUFFIXES = (("_cm_s", "cm/s"), ("_m_s", "m/s"), ("_pct", "%"), ("_deg", "°"), ("_hz", "Hz"), ("_bpm", "bpm"),
                 ("_m", "m"), ("_s", "s"))
SHOWN_CONDITIONS = ("session", "trial", "speed_m_s", "distance_m", "span_m", "participants", "people", "sensor",
                    "duration_s", "color")
"""Trial conditions with their own column (or not worth one: the session and trial names)."""


def _e(value: Any) -> str:
    return html.escape(str(value))


def readable_key(key: str) -> str:
    """``min_clearance_m`` → ``min clearance (m)``: the unit the suffix names, in words a reader expects."""
    for suffix, unit in UNIT_SUFFIXES:
        if key.endswith(suffix) and len(key) > len(suffix):
            return f"{key[: -len(suffix)].replace('_', ' ')} ({unit})"
    return key.replace("_", " ")


def readable_value(value: Any) -> str:
    """Lists joined, numbers without trailing zeros, objects as ``key value`` pairs: never raw JSON."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, list):
        return ", ".join(readable_value(v) for v in value) or "–"
    if isinstance(value, dict):
        return "; ".join(f"{readable_key(k)} {readable_value(v)}" for k, v in value.items()) or "–"
    return "–" if value is None or value == "" else str(value)


def _conditions_table(conditions: dict[str, Any]) -> str:
    """The session's conditions as rows of name and value; nested objects (protocol parameters) get their rows."""
    rows = []
    for key, value in conditions.items():
        if isinstance(value, dict):
            rows += [f'<tr><td class="text">{_e(key)}: {_e(readable_key(k))}</td>'
                     f'<td class="text">{_e(readable_value(v))}</td></tr>' for k, v in value.items()]
        else:
            rows.append(f'<tr><td class="text">{_e(readable_key(key))}</td><td class="text">{_e(readable_value(value))}</td></tr>')
    return ('<table><tr><th class="text">condition</th><th class="text">value</th></tr>' + "".join(rows) + "</table>"
            if rows else "–")


def _badge(status: str) -> str:
    kind = status if status in ("degraded", "complete") else "other"
    return f'<span class="badge {kind}">{_e(status.upper() if status == "degraded" else status)}</span>'


def _people(entry: TrialEntry) -> str:
    people = entry.conditions.get("people")
    if not isinstance(people, list) or not people:
        return readable_value(entry.conditions.get("participants") or entry.participant)
    out = []
    for p in people:
        if not isinstance(p, dict):
            continue
        extra = []
        if isinstance(p.get("yaw_deg"), (int, float)) and p["yaw_deg"]:
            extra.append(f"yaw {p['yaw_deg']:g}°")
        if isinstance(p.get("lateral_m"), (int, float)) and p["lateral_m"]:
            extra.append(f"{p['lateral_m']:+g} m sideways")
        distance = f" at {p['distance_m']:g} m" if isinstance(p.get("distance_m"), (int, float)) else ""
        out.append(f"{p.get('pseudonym', '?')}{distance}" + (f" ({', '.join(extra)})" if extra else ""))
    return "; ".join(out) or "–"


def _quality(entry: TrialEntry) -> str:
    """What each stream delivered, and why the trial is degraded if it is (the catalog's measured numbers)."""
    from rig.quality import TrialQuality, describe_streams

    quality = entry.quality
    if not quality:
        return "–"
    delivered = describe_streams(TrialQuality.from_json(quality))
    reasons = quality.get("reasons") or []
    return "; ".join([delivered, *reasons]) if delivered else "; ".join(reasons) or "–"


def _trials_table(entries: list[TrialEntry], session_conditions: dict[str, Any]) -> list[str]:
    rows = ['<table id="trials"><tr><th class="text">trial</th><th class="text">status</th><th>speed (cm/s)</th>'
            '<th>distance (m)</th><th>travel span (cm)</th><th class="text">participants</th><th class="text">sensor</th>'
            '<th>duration (s)</th><th class="text">other conditions of the trial</th>'
            '<th>odometry later than depth (ms)</th><th class="text">data quality</th><th class="text">notes</th></tr>']
    for e in entries:
        c = e.conditions
        other = {k: v for k, v in e.own_conditions(session_conditions).items() if k not in SHOWN_CONDITIONS}
        offset = e.odometry_offset_s
        span = c.get("span_m")
        cells = [f'<td class="text">{_e(e.trial.name)}</td>', f'<td class="text">{_badge(e.trial.status)}</td>',
                 f"<td>{fmt(e.speed_m_s * 100 if e.speed_m_s is not None else None, 0)}</td>",
                 f"<td>{fmt(e.distance_m, 2)}</td>",
                 f"<td>{fmt(span * 100 if isinstance(span, (int, float)) else None, 0)}</td>",
                 f'<td class="text">{_e(_people(e))}</td>', f'<td class="text">{_e(e.sensor or "–")}</td>',
                 f"<td>{fmt(e.trial.duration_s, 1)}</td>", f'<td class="text">{_e(readable_value(other))}</td>', f"<td>{fmt(offset * 1e3, 0)}</td>",
                 f'<td class="text">{_e(_quality(e))}</td>', f'<td class="note">{_e("; ".join(e.notes))}</td>']
        rows.append(f'<tr class="{"degraded" if e.degraded else ""}">' + "".join(cells) + "</tr>")
    rows.append("</table>")
    return rows


def _methods_of(entry: TrialEntry, target: Any) -> dict[str, dict[str, Any]]:
    pair = next((p for p in (entry.series.pairs if entry.series else []) if p.lidar_target == target), None)
    return pair.methods if pair else {}


def _results_table(entries: list[TrialEntry]) -> list[str]:
    groups = "".join(f"<th colspan=2>{_e(label)}</th>" for _, label in METHODS)
    rows = [f'<table id="results"><tr><th class="text" rowspan=2>trial</th><th class="text" rowspan=2>pair</th>'
            f"<th rowspan=2>UWB rate (bpm)</th><th rowspan=2>truth rate (bpm)</th>{groups}<th colspan=4>MICP</th></tr>"
            "<tr>" + "<th>rate (bpm)</th><th>rate error (bpm)</th>" * len(METHODS)
            + '<th>rel. error (%)</th><th>r (waveform)</th><th>LiDAR−UWB lag (s)</th><th class="text">scores from</th>'
            "</tr>"]
    for e in entries:
        if not e.pairs:
            continue
        for p in e.pairs:
            target = p.get("lidar_target")
            methods = _methods_of(e, target)
            truth = next((t.truth_rate_bpm for t in (e.series.targets if e.series else []) if t.target == target), None)
            cells = [f'<td class="text">{_e(e.trial.name)}</td>',
                     f'<td class="text">T{_e(target)}↔U{_e(p.get("uwb_target", "?"))}</td>',
                     f"<td>{fmt(p.get('uwb_rate_bpm'))}</td>", f"<td>{fmt(truth)}</td>"]
            for key, _ in METHODS:
                m = p if key == "micp" else methods.get(key, {})
                cells += [f"<td>{fmt(m.get('lidar_rate_bpm'))}</td>", f"<td>{fmt(m.get('rate_error_bpm'), 2)}</td>"]
            cells += [f"<td>{fmt(p.get('relative_error_pct'), 2)}</td>", f"<td>{fmt(p.get('waveform_r'), 3)}</td>",
                      f"<td>{fmt(p.get('lag_s'), 2)}</td>", f'<td class="text">{_e(p.get("source", "–"))}</td>']
            rows.append(f'<tr class="{"degraded" if e.degraded else ""}">' + "".join(cells) + "</tr>")
    rows.append("</table>")
    return rows


def _pooled_section(pooled: Pooled) -> list[str]:
    parts = [f"<p>Pooled over {len(pooled.counted)} trial(s): {_e(', '.join(pooled.counted) or 'none')}."]
    if pooled.left_out:
        parts.append(" Left out: " + _e("; ".join(f"{k} ({v})" for k, v in pooled.left_out.items())) + ".")
    if pooled.include_degraded:
        parts.append(" Degraded trials are <b>included</b> (--include-degraded).")
    parts.append("</p>")
    parts.append('<table id="pooled"><tr><th class="text">method</th><th>pairs</th><th>mean rate error (bpm)</th>'
                 "<th>SD of rate error (bpm)</th><th>mean relative error (%)</th></tr>")
    for key, s in pooled.summary().items():
        parts.append(f'<tr><td class="text">{_e(s["label"])}</td><td>{s["pairs"]}</td>'
                     f'<td>{fmt(s["mean_rate_error_bpm"], 3)}</td><td>{fmt(s["sd_rate_error_bpm"], 3)}</td>'
                     f'<td>{fmt(s["mean_relative_error_pct"], 2)}</td></tr>')
    parts.append("</table>")
    ba = pooled.bland_altman
    if ba is not None:
        parts.append(f"<p>Bland–Altman, MICP against UWB, over {ba.windows} non-overlapping {ba.window_s:g} s "
                     f"windows: bias {fmt(ba.bias_bpm, 3)} bpm, 95 % limits of agreement "
                     f"{fmt(ba.loa_low_bpm, 3)} … {fmt(ba.loa_high_bpm, 3)} bpm"
                     + (" (limits need at least 2 windows)" if ba.windows < 2 else "") + ".</p>")
    return parts


def _sweep_table(sweep: Any) -> list[str]:
    """Per swept parameter and value: the median (25–75 %) MICP relative error, per speed and per distance."""
    rows = ['<table id="sweep"><tr><th class="text">parameter</th><th>value</th><th class="text">per</th>'
            '<th>at</th><th class="text">against</th><th>pairs</th><th>no rate</th><th>median rel. error (%)</th>'
            "<th>25 % (%)</th><th>75 % (%)</th></tr>"]
    for r in sweep.rows:
        at = "all" if r.group_value is None else (f"{r.group_value * 100:g} cm/s" if r.group == "speed_m_s"
                                                   else f"{r.group_value:g} m")
        rows.append(f'<tr><td class="text">{_e(r.parameter)}</td><td>{_e(r.value)}</td>'
                    f'<td class="text">{_e(r.group.split("_")[0])}</td><td>{_e(at)}</td>'
                    f'<td class="text">{_e("UWB" if r.reference == "uwb" else "simulator truth")}</td><td>{r.n}</td><td>{r.no_rate}</td>'
                    f"<td>{fmt(r.median_relative_error_pct, 2)}</td><td>{fmt(r.q25_relative_error_pct, 2)}</td>"
                    f"<td>{fmt(r.q75_relative_error_pct, 2)}</td></tr>")
    rows.append("</table>")
    return rows


def _definitions(config: ScoreConfig) -> list[str]:
    """What every number on the page is; written from the configuration actually used."""
    items = [
        ("Respiration rate (bpm)", "Breaths per minute of a band-passed signal "
         f"({config.pipeline.rate.band_hz[0]:g}–{config.pipeline.rate.band_hz[1]:g} Hz), by counting breaths (upward "
         "zero crossings narrowed around the spectral peak; the spectral peak where too few breaths to count). "
         "The rate columns are over the whole common LiDAR/UWB span of a trial."),
        ("UWB rate", "The X4M05 radar's rate, the reference: the range bin with the strongest breathing "
         "signal, its phase turned into chest displacement (mm)."),
        ("MICP (y(t))", "The paper's method (eq. 4, signed): y(t) = ICP z − MICP z, the translation along the "
         f"optical axis that rigid ICP absorbs of the chest/abdomen RoI and MICP (RoI weight {config.pipeline.roi_weight:g}) "
         "does not. The device's own motion is common to both and cancels. y(t) is proportional to the chest "
         "motion but smaller (it is diluted by the RoI's share of the cloud), so it has its own axis in the figures."),
        ("ICP only (baseline)", "The ICP z translation alone, band-passed (paper Fig. 6): respiration plus the "
         "device's motion."),
        ("Direct RoI depth (baseline)", "After ICP alignment, minus the mean depth of the points that land on "
         "the RoI, band-passed (paper Fig. 5)."),
        ("Rate error (bpm)", f"For each method: the mean of |method rate − UWB rate| over sliding {config.window_s:g} s "
         f"windows with a {config.hop_s:g} s hop on a common {config.grid_hz:g} Hz grid, both rates estimated the same "
         "way. It is <i>not</i> the difference of the two whole-trial rates shown beside it: a rate that wanders "
         "within the trial gives a larger error than the difference of the means."),
        ("Relative error (%)", "The same mean over windows of |method − UWB| / UWB, in percent."),
        ("Waveform r, lag (s)", "The largest Pearson correlation of the band-passed MICP and UWB waveforms over "
         f"shifts of ±{config.max_lag_s:g} s; the lag is that shift (positive: the LiDAR signal runs later than the "
         "UWB one). The figures draw both signals unshifted, on the recording's timeline. With simulator truth, "
         "the MICP panel also gives each sensor's lag against the true chest motion, which says which of the "
         "two streams the LiDAR–UWB lag comes from."),
        ("Bland–Altman", f"MICP − UWB rate against their mean, in non-overlapping {config.window_s:g} s windows "
         "(overlapping windows share most of their samples, so they would make the limits look narrower than they "
         "are); bias = mean difference, limits = bias ± 1.96 SD."),
        ("Simulator truth", "In simulated recordings, the true chest displacement (/sim/truth), band-passed like "
         "the LiDAR signal, and the true mean rate. Lab recordings have none."),
        ("Odometry", "The device's displacement along the optical axis from /tf (the base's wheel odometry in "
         "recorded trials, the true pose in simulations), else /robot/telemetry, relative to the first depth frame. "
         "<i>Odometry later than depth</i>: the Δ that best explains ICP z − odometry z as velocity × Δ over the "
         "moving frames; a clock or stamping offset between the base's and the LiDAR's streams (none when still)."),
        ("Status", "complete: recorded to the end; degraded: recorded, but outside the rig profile's data-quality "
         "limits (reasons in the notes): drawn, marked, and left out of the pooled numbers unless the report is "
         "run with --include-degraded; aborted/interrupted: listed only."),
    ]
    return ['<dl class="defs">', *(f"<dt>{_e(k)}</dt><dd>{v}</dd>" for k, v in items), "</dl>"]


def _image(figure: Figure) -> str:
    data = base64.b64encode(figure.png).decode("ascii")
    return (f'<figure id="{_e(figure.name)}"><img src="data:image/png;base64,{data}" alt="{_e(figure.caption)}">'
            f"<figcaption><b>{_e(figure.name)}.png</b>: {_e(figure.caption)}</figcaption></figure>")


def render_html(session: Session, entries: list[TrialEntry], figures: list[Figure], segmentation: list[list[str]],
                pooled: Pooled, config: ScoreConfig, shown: str = "original scores (rig run / rig score)",
                sweep: Any = None) -> str:
    from rig.version import software_version

    streams = sorted({d for e in entries for d in e.trial.devices})
    recorded_with = sorted({e.software for e in entries if e.software})
    header = [("Participant", _e(session.participant)), ("Protocol", _e(session.protocol)), ("Date", _e(session.date)),
              ("Session", _e(session.id)), ("Devices", _e(", ".join(session.devices) or "–")),
              ("Streams recorded", _e(", ".join(streams) or "–")),
              ("Recorded with", _e(", ".join(f"lidar-rig {v}" for v in recorded_with) or "–")),
              ("Report by", _e(f"lidar-rig {software_version()}, "
                               f"{dt.datetime.now(dt.timezone.utc).isoformat(timespec='seconds')}")),
              ("Scores shown", _e(shown))]
    if session.notes:
        header.append(("Notes", _e(session.notes)))
    degraded = [e.trial.name for e in entries if e.degraded]
    parts = [f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{_e(session.id)}</title>'
             f"<style>{_CSS}</style></head><body>",
             f"<h1>Session {_e(session.id)}</h1>", '<dl class="header">',
             *(f"<dt>{k}</dt><dd>{v}</dd>" for k, v in header), "</dl>",
             "<h2>Session conditions</h2>", _conditions_table(session.conditions)]
    if degraded:
        parts.append(f'<p class="note"><span class="badge degraded">DEGRADED</span> {len(degraded)} trial(s) outside '
                     f"the data-quality limits: {_e(', '.join(degraded))}"
                     + (" (included in the pooled numbers, as asked)." if pooled.include_degraded else
                        " (left out of the pooled numbers; --include-degraded pools them).") + "</p>")
    parts += ['<p>Every number on this page is defined under <a href="#definitions">Definitions</a>.</p>',
              "<h2>Trials: conditions and status</h2>", *_trials_table(entries, session.conditions),
              "<h2>Rates per trial: MICP and the baselines against UWB</h2>", *_results_table(entries),
              "<h2>Pooled</h2>", *_pooled_section(pooled)]
    if segmentation:
        parts.append("<h2>Table I: segmentation, raw vs CLAHE depth</h2><table><tr><th rowspan=2>Distance (m)</th>"
                     "<th colspan=2>Details Lost (%)</th><th colspan=2>Environment (%)</th>"
                     "<th colspan=2>Rel. error &lt; 5 %</th></tr><tr>" + "<th>Raw</th><th>CLAHE</th>" * 3 + "</tr>")
        parts += ["<tr>" + "".join(f"<td>{_e(c)}</td>" for c in row) + "</tr>" for row in segmentation]
        parts.append("</table>")
    if sweep is not None:
        parts += ["<h2>Sweep</h2>", *_sweep_table(sweep)]
    session_figures = [f for f in figures if f.section == "session"]
    if session_figures:
        parts.append("<h2>Session figures</h2>")
        parts += [_image(f) for f in session_figures]
    parts += ['<h2 id="definitions">Definitions</h2>', *_definitions(config)]
    for e in entries:
        own = [f for f in figures if f.section == e.trial.name]
        if not own:
            continue
        parts.append(f'<section class="trial"><h2>Trial {_e(e.trial.name)} {_badge(e.trial.status)}</h2>'
                     f"<p>{_e(e.title())}" + (f' — <span class="note">{_e("; ".join(e.notes))}</span>' if e.notes else "")
                     + "</p>")
        parts += [_image(f) for f in own]
        parts.append("</section>")
    parts.append("</body></html>")
    return "\n".join(parts)
