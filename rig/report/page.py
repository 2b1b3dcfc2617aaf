"""The report's HTML page: session header, one row per trial pair, Table I and the figures."""

from __future__ import annotations

import datetime as dt
import html
import json
from pathlib import Path
from typing import TYPE_CHECKING

from rig.report.trials import TrialEntry, fmt

if TYPE_CHECKING:
    from rig.archive import Session


_CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:0.9em}th,td{border:1px solid #bbb;padding:4px 8px;text-align:right}
th{background:#eee}td.text{text-align:left}img{max-width:100%;border:1px solid #ddd;margin:0.5em 0}
dl{display:grid;grid-template-columns:max-content auto;gap:2px 1em}dt{font-weight:bold}.note{color:#a40}"""


def _summary_rows(entries: list[TrialEntry]) -> list[str]:
    """One row per pair (or per trial without pairs)."""
    rows = []
    for e in entries:
        notes = "; ".join(e.notes)
        pairs = e.pairs or [{}]
        for p in pairs:
            target = "–" if "lidar_target" not in p else f"T{p['lidar_target']}↔U{p.get('uwb_target', '?')}"
            cells = [(e.trial.name, "text"), (e.conditions_text(), "text"), (target, "text"),
                     (fmt(p.get("lidar_rate_bpm")), ""), (fmt(p.get("uwb_rate_bpm")), ""),
                     (fmt(p.get("rate_error_bpm"), 3), ""), (fmt(p.get("relative_error_pct")), ""),
                     (fmt(p.get("rate_pearson_r"), 3), ""), (fmt(p.get("waveform_r"), 3), ""),
                     (fmt(p.get("lag_s"), 2), ""), (e.trial.status, "text"),
                     (p.get("source", "–"), "text"), (notes, "text note")]
            rows.append("<tr>" + "".join(f'<td class="{c}">{html.escape(str(v))}</td>' if c else
                                         f"<td>{html.escape(str(v))}</td>" for v, c in cells) + "</tr>")
    return rows


def render_html(session: Session, entries: list[TrialEntry], figures: list[tuple[str, Path]],
                segmentation: list[list[str]], bland_altman_stats: dict[str, float] | None) -> str:
    from rig.version import software_version

    streams = sorted({d for e in entries for d in e.trial.devices})
    recorded_with = sorted({e.software for e in entries if e.software})
    header = [("Participant", session.participant), ("Protocol", session.protocol), ("Date", session.date),
              ("Session", session.id), ("Devices", ", ".join(session.devices) or "–"), ("Streams recorded", ", ".join(streams) or "–"),
              ("Conditions", json.dumps(session.conditions) if session.conditions else "–"),
              ("Recorded with", ", ".join(f"lidar-rig {v}" for v in recorded_with) or "–"),
              ("Report by", f"lidar-rig {software_version()}, "
                            f"{dt.datetime.now(dt.timezone.utc).isoformat(timespec='seconds')}")]
    if session.notes:
        header.append(("Notes", session.notes))
    parts = [f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{html.escape(session.id)}</title>"
             f"<style>{_CSS}</style></head><body>",
             f"<h1>Session {html.escape(session.id)}</h1><dl>",
             *(f"<dt>{html.escape(k)}</dt><dd>{html.escape(str(v))}</dd>" for k, v in header), "</dl>",
             "<h2>Trials</h2><table><tr><th>trial</th><th>conditions</th><th>pair</th><th>LiDAR rate (bpm)</th>"
             "<th>UWB rate (bpm)</th><th>|error| (bpm)</th><th>rel. error (%)</th><th>r (rates)</th>"
             "<th>r (waveform)</th><th>lag (s)</th><th>status</th><th>scores from</th><th>notes</th></tr>",
             *_summary_rows(entries), "</table>"]
    if bland_altman_stats:
        s = bland_altman_stats
        parts.append(f"<p>Bland–Altman over {s['windows']} rate windows: bias {fmt(s['bias_bpm'], 3)} bpm, "
                     f"95 % limits {fmt(s['loa_low_bpm'], 3)} … {fmt(s['loa_high_bpm'], 3)} bpm.</p>")
    if segmentation:
        parts.append("<h2>Table I: segmentation, raw vs CLAHE depth</h2><table><tr><th rowspan=2>Distance (m)</th>"
                     "<th colspan=2>Details Lost (%)</th><th colspan=2>Environment (%)</th>"
                     "<th colspan=2>Rel. error &lt; 5 %</th></tr><tr>" + "<th>Raw</th><th>CLAHE</th>" * 3 + "</tr>")
        parts += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in segmentation]
        parts.append("</table>")
    parts.append("<h2>Figures</h2>")
    for caption, path in figures:
        name = html.escape(path.name)
        parts.append(f'<figure><a href="{name}"><img src="{name}" alt="{html.escape(caption)}"></a>'
                     f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts)
