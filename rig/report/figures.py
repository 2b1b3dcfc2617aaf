"""The report's figures, one function each; drawn with matplotlib, returned as PNG bytes.

Per trial: respiration by each method against the UWB reference (and the simulator's truth) in mm,
and the ICP/MICP translations with the base's odometry. Per session, only what the pooled trials'
conditions make meaningful (:mod:`rig.report.pooled`): error against speed, against distance,
per participant, and the Bland–Altman of non-overlapping windows. Every series drawn is also
registered in a :class:`rig.report.data.PlotData`, so the CSV/JSON hold exactly what is plotted.

matplotlib is imported on first use, so that ``rig --help`` stays fast; figures use the Agg canvas
without pyplot's global state (safe in any thread).
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from rig.report.data import PlotData
from rig.report.pooled import Pooled
from rig.report.references import lag_s, odometry_offset_s
from rig.report.series import METHODS, TargetSeries
from rig.report.trials import TrialEntry, fmt

DPI = 110
METHOD_COLOURS = {"micp": "tab:blue", "icp_only": "tab:orange", "direct_roi": "tab:green"}
UWB_COLOUR, TRUTH_COLOUR, ODOMETRY_COLOUR = "tab:gray", "tab:red", "black"
STILL_TRAVEL_M = 0.005
"""Less odometry travel than this over a trial: the device stood still (no residual panel, no timing fit)."""
AXIS_NAMES = {"micp": "y(t) = ICP z − MICP z", "icp_only": "ICP z", "direct_roi": "−RoI depth"}


def _figure(width_in: float, height_in: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _png(fig: Any) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.getvalue()


def _legend(ax: Any, *others: Any, loc: str = "upper right") -> None:
    """One legend for an axis and its twins, a light grid."""
    handles, labels = ax.get_legend_handles_labels()
    for other in others:
        h, lab = other.get_legend_handles_labels()
        handles, labels = handles + h, labels + lab
    ax.legend(handles, labels, loc=loc, fontsize=7.5, framealpha=0.85)
    ax.grid(alpha=0.3)


def _zero_aligned(*axes: Any) -> None:
    """Zero at the same height on an axis and its twin, with headroom above for the legend."""
    for ax in axes:
        lines = [np.asarray(line.get_ydata(), float) for line in ax.get_lines()]
        values = np.concatenate(lines) if lines else np.zeros(1)
        top = float(np.nanmax(np.abs(values))) if np.isfinite(values).any() else 1.0
        top = top if top > 0 else 1.0
        ax.set_ylim(-1.1 * top, 1.6 * top)


def _status_mark(entry: TrialEntry) -> str:
    return "  [DEGRADED: left out of pooled statistics]" if entry.degraded else ""


def respiration_figure(entry: TrialEntry, name: str, data: PlotData) -> bytes:
    """Per target, one panel per method: its band-passed respiration (left axis, mm) against the UWB
    chest displacement and, in simulations, the true chest motion (right axis, mm).

    The signals are drawn on the recording's timeline, not shifted: the LiDAR–UWB lag measured by
    cross-correlation is stated in the panel's title, so a reader sees it and its size.
    """
    assert entry.series is not None
    targets = entry.series.targets
    pairs = {p.lidar_target: p for p in entry.series.pairs}
    rows = [(t, key, label) for t in targets for key, label in METHODS if key in t.signals]
    fig = _figure(10.5, 2.35 * len(rows) + 0.7)
    axes = fig.subplots(len(rows), 1, squeeze=False, sharex=True)[:, 0]
    for ax, (target, key, label) in zip(axes, rows):
        t, y = target.signals[key]
        pair = pairs.get(target.target)
        metrics = pair.methods.get(key, {}) if pair else {}
        scored = next((p for p in entry.pairs if p.get("lidar_target") == target.target), {}) if key == "micp" else {}
        metrics = {**metrics, **{k: v for k, v in scored.items() if v is not None}}
        panel = f"target {target.target}: {label}"
        ax.plot(t, y * 1e3, color=METHOD_COLOURS[key], lw=1.3,
                label=f"{label}: {fmt(metrics.get('lidar_rate_bpm', target.rates_bpm.get(key)))} bpm")
        data.add(name, panel, label, "t", "s", "respiration", "mm", t, y * 1e3)
        ax.set_ylabel(f"{AXIS_NAMES[key]} (mm)", color=METHOD_COLOURS[key], fontsize=8.5)
        reference = ax.twinx()
        if pair is not None:
            reference.plot(pair.grid_t_s, pair.uwb_m * 1e3, color=UWB_COLOUR, lw=1.0, alpha=0.9,
                           label=f"UWB chest displacement: {fmt(metrics.get('uwb_rate_bpm'))} bpm")
            data.add(name, panel, "UWB chest displacement", "t", "s", "displacement", "mm", pair.grid_t_s,
                     pair.uwb_m * 1e3)
        if target.truth_m.size:
            reference.plot(target.truth_t_s, target.truth_m * 1e3, color=TRUTH_COLOUR, lw=0.9, ls="--",
                           label=f"simulator truth ({target.truth_name}): {fmt(target.truth_rate_bpm)} bpm")
            data.add(name, panel, f"simulator truth {target.truth_name}", "t", "s", "chest displacement", "mm",
                     target.truth_t_s, target.truth_m * 1e3)
        if pair is not None or target.truth_m.size:
            reference.set_ylabel("UWB" + (" / truth" if target.truth_m.size else "") + " (mm)", color=UWB_COLOUR,
                                 fontsize=8.5)
            _zero_aligned(ax, reference)
        else:
            reference.set_axis_off()
        truth_lags = ""
        if key == "micp" and target.truth_m.size:
            own = lag_s(t, y, target.truth_t_s, target.truth_m)
            truth_lags = f"; vs truth: LiDAR {fmt(own, 2)} s"
            if pair is not None:
                truth_lags += f", UWB {fmt(lag_s(pair.grid_t_s, pair.uwb_m, target.truth_t_s, target.truth_m), 2)} s"
        if pair is not None:
            lag = metrics.get("lag_s")
            ax.set_title(f"{panel}: rate error {fmt(metrics.get('rate_error_bpm'), 2)} bpm (mean |Δ| over windows), "
                         f"waveform r {fmt(metrics.get('waveform_r'), 2)} at lag {fmt(lag, 2)} s "
                         f"({'LiDAR later' if (lag or 0) > 0 else 'LiDAR earlier'}){truth_lags}", fontsize=9)
        else:
            ax.set_title(f"{panel} (no UWB reference: {entry.series.uwb_problem or 'not paired'}){truth_lags}",
                         fontsize=9)
        _legend(ax, reference)
    axes[-1].set_xlabel("time since the first depth frame (s)")
    fig.suptitle(f"Respiration by method — {entry.title()}{_status_mark(entry)}", fontsize=11,
                 color="tab:red" if entry.degraded else "black")
    return _png(fig)


def _odometry_on(target: TargetSeries, entry: TrialEntry) -> np.ndarray | None:
    odometry = entry.series.odometry if entry.series else None
    if odometry is None or odometry.t_s.size < 2:
        return None
    return np.interp(target.t_s, odometry.t_s, odometry.z_m)


def translations_figure(entry: TrialEntry, name: str, data: PlotData) -> bytes:
    """Per target: ICP and MICP z translations with the base's odometry (mm); each translation minus the
    odometry (what the registration adds to the device's own motion); ICP − MICP on its own scale."""
    assert entry.series is not None and entry.series.targets
    odometry = entry.series.odometry
    moving = odometry is not None and float(np.ptp(odometry.z_m)) > STILL_TRAVEL_M
    per_target = 3 if moving else 2
    fig = _figure(10.5, 2.5 * per_target * len(entry.series.targets) + 0.7)
    axes = fig.subplots(per_target * len(entry.series.targets), 1, squeeze=False, sharex=True)[:, 0]
    for k, target in enumerate(entry.series.targets):
        panels = list(axes[per_target * k: per_target * (k + 1)])
        top = panels[0]
        panel = f"target {target.target}: translations along the optical axis"
        for label, values, style in (("ICP oo'·z", target.icp_z_m, dict(color="tab:orange", lw=1.6)),
                                     ("MICP oo'·z (RoI weight 0.2)", target.micp_z_m,
                                      dict(color="tab:blue", lw=1.0, ls="--"))):
            top.plot(target.t_s, values * 1e3, label=label, **style)
            data.add(name, panel, label, "t", "s", "translation z", "mm", target.t_s, values * 1e3)
        if odometry is not None:
            top.plot(odometry.t_s, odometry.z_m * 1e3, color=ODOMETRY_COLOUR, lw=0.8, ls=":",
                     label=f"base odometry ({odometry.source})")
            data.add(name, panel, f"base odometry {odometry.source}", "t", "s", "displacement z", "mm",
                     odometry.t_s, odometry.z_m * 1e3)
        top.set_ylabel("z (mm)")
        top.set_title(f"{panel}: " + ("the device's motion dominates both (they differ by a few mm)" if moving else
                                      "the device stands still: both follow the body's own motion"), fontsize=9)
        _legend(top, loc="best")
        if moving:
            middle = panels[1]
            z_odo = _odometry_on(target, entry)
            panel = f"target {target.target}: translation minus odometry"
            for label, values, colour in (("ICP − odometry", target.icp_z_m, "tab:orange"),
                                          ("MICP − odometry", target.micp_z_m, "tab:blue")):
                residual = (values - z_odo) * 1e3
                middle.plot(target.t_s, residual, color=colour, lw=1.0, label=label)
                data.add(name, panel, label, "t", "s", "residual z", "mm", target.t_s, residual)
            middle.set_ylabel("residual (mm)")
            offset = odometry_offset_s(target.t_s, target.icp_z_m, odometry)
            timing = (f"; odometry stamped {abs(offset) * 1e3:.0f} ms {'later' if offset > 0 else 'earlier'} than "
                      "depth (residual ∝ velocity)" if np.isfinite(offset) else "")
            middle.set_title(f"{panel}: breathing + odometry error (mm){timing}", fontsize=9)
            _legend(middle, loc="best")
        bottom = panels[-1]
        panel = f"target {target.target}: ICP − MICP"
        raw = (target.icp_z_m - target.micp_z_m) * 1e3
        bottom.plot(target.t_s, raw, color="tab:purple", lw=0.9, alpha=0.6, label="ICP − MICP, per frame")
        data.add(name, panel, "ICP − MICP per frame", "t", "s", "difference", "mm", target.t_s, raw)
        t_y, y = target.signals["micp"]
        bottom.plot(t_y, y * 1e3, color="black", lw=1.3, label="band-passed y(t) (eq. 4, signed)")
        data.add(name, panel, "band-passed y(t)", "t", "s", "difference", "mm", t_y, y * 1e3)
        bottom.set_ylabel("difference (mm)")
        bottom.set_title(f"{panel}: the respiration signal, on its own scale", fontsize=9)
        _legend(bottom, loc="best")
    axes[-1].set_xlabel("time since the first depth frame (s)")
    fig.suptitle(f"Device motion elimination — {entry.title()}{_status_mark(entry)}", fontsize=11,
                 color="tab:red" if entry.degraded else "black")
    return _png(fig)


CONDITION_AXES = {"speed_m_s": ("device speed", "cm/s", 100.0), "distance_m": ("distance to the participant", "m", 1.0)}


def error_vs_condition(pooled: Pooled, attribute: str, name: str, session_title: str, data: PlotData) -> bytes:
    """Fig. 11 with the baselines: each method's rate error and relative error against one varied condition,
    and MICP's rate error again on its own scale (beside the baselines it sits on the axis).

    One line per method through the mean over the pooled pairs at each value; each pair is a dot.
    """
    axis_name, unit, scale = CONDITION_AXES[attribute]
    fig = _figure(13, 4.4)
    axes = fig.subplots(1, 3)
    panels = (("rate_error_bpm", "rate error (bpm)", "(a) rate error: mean |method − UWB| over windows", METHODS),
              ("relative_error_pct", "relative error (%)", "(b) relative error: mean |method − UWB| / UWB", METHODS),
              ("rate_error_bpm", "MICP rate error (bpm)", "(c) MICP alone, on its own scale", METHODS[:1]))
    for ax, (key, ylabel, title, methods) in zip(axes, panels):
        unit_y = "bpm" if key == "rate_error_bpm" else "%"
        for method, label in methods:
            scores = [s for s in pooled.scores if s.method == method and getattr(s, attribute) is not None]
            if not scores:
                continue
            xs = np.array([getattr(s, attribute) * scale for s in scores])
            ys = np.array([getattr(s, key) for s in scores])
            ax.scatter(xs, ys, color=METHOD_COLOURS[method], s=14, alpha=0.5)
            values = sorted(set(xs.tolist()))
            means = [float(np.nanmean(ys[xs == v])) for v in values]
            ax.plot(values, means, color=METHOD_COLOURS[method], marker="o", lw=1.5, label=label)
            data.add(name, title, f"{label} per pair", axis_name, unit, ylabel, unit_y, xs, ys)
            data.add(name, title, f"{label} mean", axis_name, unit, ylabel, unit_y, values, means)
        if key == "relative_error_pct":
            ax.axhline(5.0, color="tab:red", ls=":", lw=1, label="5 % (paper's bound)")
        ax.set_xticks(sorted({v * scale for v in pooled.varied[attribute]}))
        ax.set_xlabel(f"{axis_name} ({unit})")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=9.5)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.legend(*axes[1].get_legend_handles_labels(), loc="outside lower center", ncols=4, fontsize=8.5)
    fig.suptitle(f"Rate error against {axis_name}, MICP and the baselines — {session_title} "
                 f"({len(pooled.counted)} trials pooled)", fontsize=11)
    return _png(fig)


def error_by_person(pooled: Pooled, name: str, session_title: str, data: PlotData) -> bytes:
    """Fig. 10 with the baselines: mean rate error and relative error per participant (SD whiskers)."""
    people = pooled.people
    fig = _figure(max(7.0, 1.6 * len(people) + 4), 4.6)
    axes = fig.subplots(1, 2)
    width = 0.8 / len(METHODS)
    x = np.arange(len(people))
    for ax, (key, ylabel, title) in zip(axes, (
            ("rate_error_bpm", "rate error (bpm), mean ± SD", "(a) rate error: mean |method − UWB| over windows"),
            ("relative_error_pct", "relative error (%), mean ± SD", "(b) relative error"))):
        for m, (method, label) in enumerate(METHODS):
            values = [[getattr(s, key) for s in pooled.scores if s.method == method and s.person == person]
                      for person in people]
            means = [float(np.nanmean(v)) if v else np.nan for v in values]
            spread = [float(np.nanstd(v, ddof=1)) if len(v) > 1 else 0.0 for v in values]
            ax.bar(x + (m - (len(METHODS) - 1) / 2) * width, means, width, yerr=spread, capsize=3,
                   color=METHOD_COLOURS[method], label=label)
            data.add(name, title, f"{label} mean", "participant", "", key, "bpm" if "bpm" in key else "%",
                     people, means)
            data.add(name, title, f"{label} SD", "participant", "", key, "bpm" if "bpm" in key else "%",
                     people, spread)
        if key == "relative_error_pct":
            ax.axhline(5.0, color="tab:red", ls=":", lw=1, label="5 % (paper's bound)")
        ax.set_xticks(x, people)
        ax.set_xlabel("participant")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=9.5)
        ax.grid(axis="y", alpha=0.3)
    fig.legend(*axes[1].get_legend_handles_labels(), loc="outside lower center", ncols=4, fontsize=8.5)
    fig.suptitle(f"Rate error per participant — {session_title}", fontsize=11)
    return _png(fig)


def bland_altman_figure(pooled: Pooled, name: str, session_title: str, data: PlotData) -> bytes:
    """MICP − UWB against their mean over non-overlapping windows, bias and 95 % limits drawn."""
    ba = pooled.bland_altman
    assert ba is not None
    lidar, uwb = np.asarray(ba.lidar_bpm), np.asarray(ba.uwb_bpm)
    labels = np.asarray(ba.labels)
    fig = _figure(8, 5.2)
    ax = fig.subplots()
    for trial in ba.trials:
        pick = labels == trial
        mean, diff = (lidar[pick] + uwb[pick]) / 2, lidar[pick] - uwb[pick]
        ax.scatter(mean, diff, s=26, alpha=0.85, label=f"{trial} ({int(pick.sum())} window{'s' if pick.sum() != 1 else ''})")
        data.add(name, "Bland–Altman", trial, "mean of LiDAR and UWB rate", "bpm", "LiDAR − UWB rate", "bpm",
                 mean, diff)
    ax.axhline(ba.bias_bpm, color="black", lw=1.2, label=f"bias {ba.bias_bpm:+.3f} bpm")
    lines = [("bias", ba.bias_bpm)]
    if np.isfinite(ba.loa_low_bpm):
        for level, label in ((ba.loa_low_bpm, "bias − 1.96 SD"), (ba.loa_high_bpm, "bias + 1.96 SD")):
            ax.axhline(level, color="tab:red", ls="--", lw=1, label=f"{label}: {level:+.3f} bpm")
            lines.append((label, level))
    data.add(name, "Bland–Altman", "bias and limits of agreement", "line", "", "LiDAR − UWB rate", "bpm",
             [label for label, _ in lines], [v for _, v in lines])
    ax.axhline(0, color="tab:gray", lw=0.6)
    ax.set_xlabel("mean of LiDAR (MICP) and UWB rate (bpm)")
    ax.set_ylabel("LiDAR − UWB rate (bpm)")
    ax.set_title(f"Bland–Altman, MICP vs UWB: {ba.windows} non-overlapping {ba.window_s:g} s windows from "
                 f"{len(ba.trials)} trials — {session_title}", fontsize=9.5)
    ax.legend(fontsize=7.5, loc="best")
    ax.grid(alpha=0.3)
    return _png(fig)


SEGMENTATION_HEADER = ["Distance (m)", "Details Lost (%) raw", "Details Lost (%) CLAHE", "Environment (%) raw",
                       "Environment (%) CLAHE", "Rel. error < 5 % raw", "Rel. error < 5 % CLAHE"]


def table1_segmentation(rows: list[list[str]], session_title: str) -> bytes:
    """Table I as an image (the same cells as the HTML table)."""
    fig = _figure(10, 0.4 * len(rows) + 1.1)
    ax = fig.subplots()
    ax.axis("off")
    header = [h.replace(" raw", "\nraw").replace(" CLAHE", "\nCLAHE") for h in SEGMENTATION_HEADER]
    table = ax.table(cellText=rows, colLabels=header, loc="center", cellLoc="center")  # DejaVu Sans has ✓ ✗
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    table.scale(1, 1.6)
    for (row, _col), cell in table.get_celld().items():
        if row == 0:
            cell.set_facecolor("#e8e8e8")
            cell.set_height(cell.get_height() * 1.6)
    ax.set_title(f"Table I: segmentation of raw and CLAHE-enhanced depth — {session_title}", fontsize=10)
    return _png(fig)
