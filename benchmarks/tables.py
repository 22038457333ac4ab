"""What every benchmark's table needs: percentiles, and the hand-kept notes of its results file."""

from __future__ import annotations

import math
import statistics
from pathlib import Path


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (inclusive method); nan for no values."""
    if not values:
        return math.nan
    if len(values) == 1:
        return values[0]
    return statistics.quantiles(values, n=100, method="inclusive")[int(q) - 1]


def kept_notes(results: Path, marker: str) -> str:
    """The text after `marker` in `results` (runs and readings recorded by hand), kept when the
    benchmark rewrites the table above it."""
    text = results.read_text() if results.exists() else ""
    return text.split(marker, 1)[1].rstrip("\n") + "\n" if marker in text else "\n"
