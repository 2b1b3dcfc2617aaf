"""Strict JSON for every ``--json``: non-finite numbers become ``null``, never the invalid ``NaN``."""

from __future__ import annotations

import json
import math
from typing import Any


def clean(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (containers walked, dataclass-free)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    return value


def dumps(value: Any, **kwargs: Any) -> str:
    """One strict JSON document (``allow_nan=False`` after :func:`clean`); ``default`` as json.dumps."""
    return json.dumps(clean(value), allow_nan=False, **kwargs)


__all__ = ["clean", "dumps"]
