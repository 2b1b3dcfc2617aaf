"""Every number the report plots, kept as the figures draw it, for ``plotted.csv`` and ``report.json``.

A reader who wants to re-plot, check or pool a figure should not have to scrape a PNG: each figure
function registers each series it draws here (figure, panel, series, x and y with their units),
and the same values go to the CSV (one row per point) and to the JSON (one array per series).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np

CSV_COLUMNS = ("figure", "panel", "series", "x_name", "x_unit", "y_name", "y_unit", "index", "x", "y")


@dataclass
class PlottedSeries:
    figure: str
    """The PNG's name without ``.png``."""
    panel: str
    series: str
    x_name: str
    x_unit: str
    y_name: str
    y_unit: str
    x: list[float | str]
    """Numbers, or labels on a categorical axis (trials, participants)."""
    y: list[float | None]


def _number(value: Any) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


class PlotData:
    """The collector the figures write into."""

    def __init__(self) -> None:
        self.series: list[PlottedSeries] = []

    def add(self, figure: str, panel: str, series: str, x_name: str, x_unit: str, y_name: str, y_unit: str,
            x: Sequence[Any] | np.ndarray, y: Sequence[Any] | np.ndarray) -> None:
        xs = [v if isinstance(v, str) else _number(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
        ys = [_number(v) for v in (y.tolist() if isinstance(y, np.ndarray) else y)]
        if len(xs) != len(ys):
            raise ValueError(f"{figure}/{panel}/{series}: {len(xs)} x values but {len(ys)} y values")
        self.series.append(PlottedSeries(figure, panel, series, x_name, x_unit, y_name, y_unit, xs, ys))

    def figures(self) -> list[str]:
        return sorted({s.figure for s in self.series})

    def to_json(self) -> list[dict[str, Any]]:
        return [asdict(s) for s in self.series]

    def to_csv(self) -> str:
        """One row per plotted point; an empty cell where a value is missing (NaN)."""
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(CSV_COLUMNS)
        for s in self.series:
            for k, (x, y) in enumerate(zip(s.x, s.y)):
                writer.writerow([s.figure, s.panel, s.series, s.x_name, s.x_unit, s.y_name, s.y_unit, k,
                                 "" if x is None else (x if isinstance(x, str) else repr(x)),
                                 "" if y is None else repr(y)])
        return out.getvalue()
