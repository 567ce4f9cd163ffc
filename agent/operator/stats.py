"""The cell's counters from its jobs, as pure functions: jobs per hour, success rate, mean cycle
time and the cycle times of the last hours (the page plots them)."""

from __future__ import annotations

from typing import Any

HOUR_NS = 3_600_000_000_000
PLOT_HOURS = 4
MIN_SPAN_S = 60.0  # a rate over less than a minute of jobs says little: the span counts as a minute


def job_stats(rows: list[dict[str, Any]], now_ns: int) -> dict[str, Any]:
    """`rows`: the view's jobs (`state`, `stamp_ns` of their last change, `cycle_s`)."""
    terminal = [r for r in rows if r["state"] in ("loaded", "failed", "rejected")]
    loaded = [r for r in terminal if r["state"] == "loaded"]
    last_hour = [r for r in loaded if now_ns - r["stamp_ns"] <= HOUR_NS]
    if last_hour:
        span_s = max((now_ns - min(r["stamp_ns"] for r in last_hour)) / 1e9, MIN_SPAN_S)
        per_hour = len(last_hour) / span_s * 3600.0
    else:
        per_hour = 0.0
    cycles = [r["cycle_s"] for r in loaded if r["cycle_s"] is not None]
    plot = sorted([int(r["stamp_ns"] // 1_000_000), round(r["cycle_s"], 3), r["state"]] for r in terminal
                  if r["cycle_s"] is not None and now_ns - r["stamp_ns"] <= PLOT_HOURS * HOUR_NS)
    return {
        "jobs": len(rows),
        "terminal": len(terminal),
        "loaded": len(loaded),
        "jobs_per_hour": round(per_hour, 1),
        "success_rate": round(len(loaded) / len(terminal), 4) if terminal else None,
        "mean_cycle_s": round(sum(cycles) / len(cycles), 3) if cycles else None,
        "cycles": plot,
        "plot_hours": PLOT_HOURS,
    }
