"""One percentile for every bench and every figure in the docs.

Definition: linear interpolation between the closest ranks — numpy's default method (Hyndman &
Fan's type 7): for n sorted values, p-th percentile = v[h] + (h - floor h)(v[h+1] - v[h]) with
h = (n - 1) p / 100. p50 of an even count is the mean of the middle two; p99 of fewer than 101
values lies between the two largest.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100) of `values`; NaN when there are none."""
    if len(values) == 0:
        return float("nan")
    return float(np.percentile(np.asarray(values, dtype=float), q))


def summary(values: Sequence[float], scale: float = 1.0) -> dict[str, float]:
    """{"n", "p50", "p99", "max"} of `values` times `scale` (e.g. 1e3 for seconds -> ms)."""
    v = [scale * float(x) for x in values]
    return {"n": len(v), "p50": percentile(v, 50), "p99": percentile(v, 99), "max": max(v, default=float("nan"))}
