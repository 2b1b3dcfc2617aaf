"""The report's figures, one function each, named after the paper's figures; drawn with matplotlib.

Each function takes the trials' entries (:class:`rig.report.trials.TrialEntry`), writes one PNG and
returns its path (None where nothing can be drawn). matplotlib is imported on first use, so that
`rig --help` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rig.report.trials import TrialEntry, fmt

DPI = 110


def _figure(width_in: float, height_in: float) -> Any:
    """A figure on the Agg canvas, without pyplot's global state (safe in any process or thread)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _normalised(x: np.ndarray) -> np.ndarray:
    spread = float(np.std(x))
    return (x - np.mean(x)) / spread if spread > 0 else x - np.mean(x)


def _legend_and_grid(ax: Any) -> None:
    """A panel of a time-series figure: its legend top right, a light grid."""
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)


def _save_over_time(fig: Any, axes: Any, title: str, path: Path) -> Path:
    """Finish a figure of panels over one time axis: label it below the last panel, title, write."""
    axes[-1].set_xlabel("time since the first depth frame (s)")
    fig.suptitle(title, fontsize=11)
    fig.savefig(path)
    return path


def fig8_waveform(entry: TrialEntry, path: Path) -> Path:
    """Fig. 8/12: both band-passed signals normalised, the LiDAR shifted by the measured lag."""
    assert entry.series is not None and entry.series.pairs
    pairs = entry.series.pairs
    fig = _figure(10, 2.8 * len(pairs) + 0.6)
    axes = fig.subplots(len(pairs), 1, squeeze=False)[:, 0]
    for ax, pair in zip(axes, pairs):
        scores = next((p for p in entry.pairs if p.get("lidar_target") == pair.lidar_target), pair.metrics)
        lag = pair.metrics.get("lag_s")
        lag = float(lag) if lag is not None and np.isfinite(lag) else 0.0
        ax.plot(pair.grid_t_s, _normalised(pair.uwb_m), color="tab:gray", lw=1.6,
                label=f"UWB reference, {fmt(scores.get('uwb_rate_bpm'))} bpm")
        ax.plot(pair.grid_t_s - lag, _normalised(pair.lidar_m), color="tab:blue", lw=1.2,
                label=f"LiDAR (MICP), {fmt(scores.get('lidar_rate_bpm'))} bpm, shifted {-lag:+.2f} s")
        ax.set_ylabel("normalised amplitude (z-score)")
        ax.set_title(f"LiDAR target {pair.lidar_target} ↔ UWB reflector {pair.uwb_target} at "
                     f"{fmt(pair.metrics.get('uwb_range_m'))} m: waveform r = {fmt(scores.get('waveform_r'), 3)}, "
                     f"lag {fmt(scores.get('lag_s'), 2)} s", fontsize=9)
        _legend_and_grid(ax)
    return _save_over_time(fig, axes, f"Respiration, LiDAR vs UWB — {entry.title()}", path)


def fig6_translations(entry: TrialEntry, path: Path) -> Path:
    """Fig. 6–8: oo' along z from ICP and MICP (mm) and their difference, per target."""
    assert entry.series is not None and entry.series.targets
    targets = entry.series.targets
    fig = _figure(10, 4.6 * len(targets) + 0.4)
    axes = fig.subplots(2 * len(targets), 1, squeeze=False)[:, 0]
    for k, target in enumerate(targets):
        top, bottom = axes[2 * k], axes[2 * k + 1]
        top.plot(target.t_s, target.icp_z_m * 1e3, color="tab:orange", lw=1.3, label="ICP oo'·z")
        top.plot(target.t_s, target.micp_z_m * 1e3, color="tab:green", lw=1.0, ls="--", label="MICP oo'·z (RoI weight 0.2)")
        top.set_ylabel("translation z (mm)")
        top.set_title(f"target {target.target}: ICP and MICP translation along the optical axis", fontsize=9)
        _legend_and_grid(top)
        bottom.plot(target.t_s, (target.icp_z_m - target.micp_z_m) * 1e3, color="tab:purple", lw=0.9, alpha=0.6,
                    label="ICP − MICP, raw")
        bottom.plot(target.respiration_t_s, target.respiration_m * 1e3, color="black", lw=1.3,
                    label="ICP − MICP, band-passed y(t)")
        bottom.set_ylabel("difference (mm)")
        bottom.set_title(f"target {target.target}: respiration y(t) (eq. 4, signed)", fontsize=9)
        _legend_and_grid(bottom)
    return _save_over_time(fig, axes, f"Device motion elimination — {entry.title()}", path)


def _scored_pairs(entries: list[TrialEntry]) -> list[tuple[TrialEntry, dict[str, Any]]]:
    """(entry, pair) with a finite rate error, from plottable trials only."""
    return [(e, p) for e in entries if e.plottable for p in e.pairs
            if p.get("rate_error_bpm") is not None and np.isfinite(p["rate_error_bpm"])]


def fig10_error_by_participant(entries: list[TrialEntry], path: Path, session_title: str) -> Path | None:
    """Fig. 10: mean rate error and relative error per participant (bars per LiDAR sensor, SD whiskers)."""
    pairs = _scored_pairs(entries)
    if not pairs:
        return None
    people = sorted({e.pair_label(p) for e, p in pairs})
    sensors = sorted({e.sensor or "LiDAR" for e, _ in pairs})
    fig = _figure(max(6.5, 1.3 * len(people) * len(sensors) + 3), 4.5)
    axes = fig.subplots(1, 2)
    metrics = (("rate_error_bpm", "respiration rate error (bpm), mean ± SD", "(a) rate error, LiDAR vs UWB"),
               ("relative_error_pct", "relative error (%), mean ± SD", "(b) relative error, LiDAR vs UWB"))
    width = 0.8 / len(sensors)
    x = np.arange(len(people))
    for ax, (key, ylabel, title) in zip(axes, metrics):
        for s, sensor in enumerate(sensors):
            values = [[p[key] for e, p in pairs if e.pair_label(p) == person and (e.sensor or "LiDAR") == sensor
                       and p.get(key) is not None] for person in people]
            means = [float(np.mean(v)) if v else np.nan for v in values]
            spread = [float(np.std(v)) if len(v) > 1 else 0.0 for v in values]
            bars = ax.bar(x + (s - (len(sensors) - 1) / 2) * width, means, width, yerr=spread, capsize=3,
                          label=f"{sensor} (n = {sum(len(v) for v in values)} trial pairs)")
            ax.bar_label(bars, labels=[fmt(m, 2) for m in means], label_type="center", fontsize=8, color="white")
        if key == "relative_error_pct":
            ax.axhline(5.0, color="tab:red", ls=":", lw=1, label="5 % (paper's bound)")
        ax.set_xticks(x, people)
        ax.set_xlabel("participant")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    # One legend below both panels: inside, it hides the bars.
    fig.legend(*axes[1].get_legend_handles_labels(), loc="outside lower center", ncols=len(sensors) + 1, fontsize=8)
    fig.suptitle(f"Overall performance — {session_title}", fontsize=11)
    fig.savefig(path)
    return path


def fig11_error_vs_distance_speed(entries: list[TrialEntry], path: Path, session_title: str) -> Path | None:
    """Fig. 11: rate error against distance (a) and speed (b); one line per participant."""
    pairs = _scored_pairs(entries)
    if not pairs:
        return None
    fig = _figure(11, 4.2)
    axes = fig.subplots(1, 2)
    panels = (("distance_m", 1.0, "distance to the participant (m)", "(a) distance"),
              ("speed_m_s", 100.0, "device speed (cm/s)", "(b) speed"))
    for ax, (attribute, scale, xlabel, title) in zip(axes, panels):
        drawn = False
        for person in sorted({e.pair_label(p) for e, p in pairs}):
            by_x: dict[float, list[float]] = {}
            for e, p in pairs:
                value = getattr(e, attribute)
                if e.pair_label(p) == person and value is not None:
                    by_x.setdefault(value * scale, []).append(p["rate_error_bpm"])
            if by_x:
                xs = sorted(by_x)
                ax.plot(xs, [np.mean(by_x[v]) for v in xs], marker="o", label=person)
                drawn = True
        if not drawn:
            ax.text(0.5, 0.5, f"no trial records its {attribute}", ha="center", va="center", transform=ax.transAxes)
        else:
            ax.legend(title="participant", fontsize=8)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("respiration rate error (bpm)")
        ax.set_title(title, fontsize=10)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.suptitle(f"Impact of distance and speed — {session_title}", fontsize=11)
    fig.savefig(path)
    return path


def bland_altman_points(entries: list[TrialEntry]) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(trial label, LiDAR bpm, UWB bpm) of every plottable pair's rate windows."""
    out = []
    for e in entries:
        if not e.plottable:
            continue
        for p in e.pairs:
            lidar = np.asarray([np.nan if v is None else v for v in p.get("lidar_window_bpm") or []], float)
            uwb = np.asarray([np.nan if v is None else v for v in p.get("uwb_window_bpm") or []], float)
            if lidar.size and lidar.size == uwb.size:
                ok = np.isfinite(lidar) & np.isfinite(uwb)
                if ok.any():
                    label = e.trial.name + (f"/T{p['lidar_target']}" if len(e.pairs) > 1 else "")
                    out.append((label, lidar[ok], uwb[ok]))
    return out


def bland_altman_plot(entries: list[TrialEntry], path: Path, session_title: str) -> tuple[Path, dict[str, float]] | None:
    """Difference against mean of the windowed rate pairs of all trials, bias and 95 % limits drawn."""
    from rig.score import bland_altman

    points = bland_altman_points(entries)
    if not points:
        return None
    lidar = np.concatenate([p[1] for p in points])
    uwb = np.concatenate([p[2] for p in points])
    bias, low, high = bland_altman(lidar, uwb)
    fig = _figure(7.5, 5)
    ax = fig.subplots()
    for label, l_bpm, u_bpm in points:
        ax.scatter((l_bpm + u_bpm) / 2, l_bpm - u_bpm, s=22, alpha=0.8, label=f"{label} ({l_bpm.size} windows)")
    ax.axhline(bias, color="black", lw=1.2, label=f"bias {bias:+.3f} bpm")
    if np.isfinite(low):
        for level, name in ((low, "−1.96 SD"), (high, "+1.96 SD")):
            ax.axhline(level, color="tab:red", ls="--", lw=1, label=f"{name}: {level:+.3f} bpm")
    ax.axhline(0, color="tab:gray", lw=0.6)
    ax.set_xlabel("mean of LiDAR and UWB rate (bpm)")
    ax.set_ylabel("LiDAR − UWB rate (bpm)")
    ax.set_title(f"Bland–Altman, {lidar.size} rate windows — {session_title}", fontsize=10)
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    fig.savefig(path)
    return path, {"bias_bpm": bias, "loa_low_bpm": low, "loa_high_bpm": high, "windows": int(lidar.size)}


SEGMENTATION_HEADER = ["Distance (m)", "Details Lost (%) raw", "Details Lost (%) CLAHE", "Environment (%) raw",
                       "Environment (%) CLAHE", "Rel. error < 5 % raw", "Rel. error < 5 % CLAHE"]


def table1_segmentation(rows: list[list[str]], path: Path, session_title: str) -> Path:
    """Table I as an image (the same cells as the HTML table)."""
    fig = _figure(10, 0.4 * len(rows) + 1.1)
    ax = fig.subplots()
    ax.axis("off")
    header = [h.replace(" raw", "\nraw").replace(" CLAHE", "\nCLAHE") for h in SEGMENTATION_HEADER]
    # DejaVu Sans (matplotlib's default) has ✓ and ✗.
    table = ax.table(cellText=rows, colLabels=header, loc="center", cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    table.scale(1, 1.6)
    for (row, _col), cell in table.get_celld().items():
        if row == 0:
            cell.set_facecolor("#e8e8e8")
            cell.set_height(cell.get_height() * 1.6)
    ax.set_title(f"Table I: segmentation of raw and CLAHE-enhanced depth — {session_title}", fontsize=10)
    fig.savefig(path)
    return path
