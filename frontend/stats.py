"""One summary of a list of timings (or any samples) for metrics.json."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def summary(values: Sequence[float]) -> dict:
    """{n, median, p95, mean, max} of `values`; the statistics are None (JSON null) when empty."""
    if len(values) == 0:
        return {"n": 0, "median": None, "p95": None, "mean": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {"n": int(a.size), "median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "mean": float(a.mean()), "max": float(a.max())}
