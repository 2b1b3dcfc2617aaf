"""``rig report --sweep``: the error of every stored settings of a session against each parameter they vary.

The settings compared are every settings hash under which ``rig reanalyze`` stored results for the
session's trials; the parameters are the settings keys whose values differ between them (what the
``--sweep`` varied). For each parameter value, the MICP rate error of the trials' pairs is pooled
over the other parameters' values (one parameter swept: exactly its values) and summarised as the
median and the interquartile range, per speed and per distance the trials took: against the UWB
reference (relative error over the rate windows, as scoring computes it) and, in simulated
recordings, against the simulator's true mean rate.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from rig.errors import RigError
from rig.report.data import PlotData

if TYPE_CHECKING:
    from rig.archive import Analysis
    from rig.report.trials import TrialEntry

GROUPS = (("speed_m_s", "speed", "cm/s", 100.0), ("distance_m", "distance", "m", 1.0))
REFERENCES = (("uwb", "against UWB (windowed relative error)"), ("truth", "against the simulator's true rate"))


@dataclass
class SweepRow:
    parameter: str
    value: Any
    group: str
    """``speed_m_s`` or ``distance_m``."""
    group_value: float | None
    reference: str
    """``uwb`` or ``truth``."""
    n: int
    """Pairs (or simulated people) with an error."""
    no_rate: int
    """Pairs that gave no rate under this value (no error to count; e.g. roi_weight=1, where MICP is ICP)."""
    median_relative_error_pct: float
    q25_relative_error_pct: float
    q75_relative_error_pct: float


@dataclass
class Sweep:
    parameters: list[str]
    settings: dict[str, dict[str, Any]]
    """Per settings hash: the value of each parameter under it."""
    rows: list[SweepRow] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"parameters": self.parameters, "settings": self.settings, "rows": [r.__dict__ for r in self.rows]}


def _value(settings: dict[str, Any], key: str) -> Any:
    from rig.reanalyze.settings import flatten

    flat = flatten(settings)
    return flat.get(f"pipeline.{key}", flat.get(key))


def _errors(analysis: Analysis, reference: str) -> list[float]:
    """The analysis's relative errors (%), NaN where a pair (or simulated person) gave no rate."""
    scores = analysis.scores or {}
    if reference == "uwb":
        values = [p.get("relative_error_pct") for p in scores.get("pairs", [])]
    else:
        values = [t.get("relative_error_pct") for t in scores.get("truth", [])]
    return [float(v) if isinstance(v, (int, float)) and np.isfinite(v) else float("nan") for v in values]


def sweep_of(analyses: list[Analysis], entries: list[TrialEntry]) -> Sweep:
    """The sweep's numbers (see the module docstring); RigError when fewer than two settings are stored."""
    from rig.reanalyze.settings import differences

    ok = [a for a in analyses if a.status == "ok"]
    settings = {a.settings_hash: a.settings for a in ok}
    if len(settings) < 2:
        raise RigError(f"--sweep: results under {len(settings)} settings are stored for this session; a sweep needs "
                       "two or more (rig reanalyze SESSION --sweep KEY=V1,V2,…)")
    parameters = [p for p in differences(list(settings.values())) if p != "format"]
    sweep = Sweep(parameters, {h: {p: _value(s, p) for p in parameters} for h, s in settings.items()})
    conditions = {e.trial.id: {"speed_m_s": e.speed_m_s, "distance_m": e.distance_m} for e in entries}
    for parameter in parameters:
        values = sorted({_key(v[parameter]) for v in sweep.settings.values()}, key=_order)
        for group, *_ in GROUPS:
            levels = sorted({c[group] for c in conditions.values() if c[group] is not None}) or [None]
            for reference, _label in REFERENCES:
                for level in levels:
                    for value in values:
                        errors = [x for a in ok if _key(sweep.settings[a.settings_hash][parameter]) == value
                                  and conditions.get(a.trial_id, {}).get(group) == level
                                  for x in _errors(a, reference)]
                        if not errors:
                            continue
                        finite = np.array([x for x in errors if np.isfinite(x)])
                        q25, median, q75 = (np.percentile(finite, [25, 50, 75]) if finite.size
                                            else (float("nan"),) * 3)
                        sweep.rows.append(SweepRow(parameter, _plain_value(value), group, level, reference,
                                                   int(finite.size), int(len(errors) - finite.size), float(median),
                                                   float(q25), float(q75)))
    return sweep


def _key(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def _plain_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _order(value: Any) -> tuple[int, Any]:
    return (0, value) if isinstance(value, (int, float)) and not isinstance(value, bool) else (1, str(value))


def sweep_figure(sweep: Sweep, parameter: str, name: str, session_title: str, data: PlotData) -> bytes:
    """Median MICP error (IQR whiskers) against one swept parameter: a line per speed (left) and per
    distance (right); a second row against the simulator's truth where the recordings have it."""
    from rig.report.figures import _figure, _png

    rows = [r for r in sweep.rows if r.parameter == parameter]
    references = [ref for ref, _ in REFERENCES if any(r.reference == ref for r in rows)]
    fig = _figure(12, 3.9 * max(len(references), 1) + 0.6)
    axes = fig.subplots(max(len(references), 1), len(GROUPS), squeeze=False)
    values = sorted({_key(v[parameter]) for v in sweep.settings.values()}, key=_order)
    numeric = all(_order(v)[0] == 0 for v in values)
    for i, reference in enumerate(references):
        label = dict(REFERENCES)[reference]
        for j, (group, group_name, unit, scale) in enumerate(GROUPS):
            ax = axes[i][j]
            mine = [r for r in rows if r.reference == reference and r.group == group]
            for level in sorted({r.group_value for r in mine}, key=lambda v: (v is None, v or 0)):
                line = sorted((r for r in mine if r.group_value == level), key=lambda r: _order(_key(r.value)))
                xs = [float(r.value) if numeric else values.index(_key(r.value)) for r in line]
                med = np.array([r.median_relative_error_pct for r in line])
                low = med - np.array([r.q25_relative_error_pct for r in line])
                high = np.array([r.q75_relative_error_pct for r in line]) - med
                series = "all trials" if level is None else f"{level * scale:g} {unit}"
                ax.errorbar(xs, med, yerr=[low, high], marker="o", capsize=3, lw=1.3, label=series)
                panel = f"{label}, per {group_name}"
                data.add(name, panel, f"{series} median", parameter, "", "relative error", "%", xs, med)
                data.add(name, panel, f"{series} q25", parameter, "", "relative error", "%", xs,
                         [r.q25_relative_error_pct for r in line])
                data.add(name, panel, f"{series} q75", parameter, "", "relative error", "%", xs,
                         [r.q75_relative_error_pct for r in line])
            if not numeric:
                ax.set_xticks(range(len(values)), [str(v) for v in values])
            ax.set_xlabel(parameter)
            ax.set_ylabel("MICP relative rate error (%)")
            ax.set_title(f"{label}, per {group_name}: median, whiskers 25–75 %", fontsize=9)
            ax.set_ylim(bottom=0)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7.5, loc="best")
    fig.suptitle(f"Sweep of {parameter}: {len(values)} values — {session_title}", fontsize=11)
    return _png(fig)


__all__ = ["Sweep", "SweepRow", "sweep_of", "sweep_figure"]
