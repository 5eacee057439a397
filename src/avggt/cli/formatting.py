"""Numbers and tables as the command line prints them (the README's style), and a run's peak memory."""

from __future__ import annotations

import math
from typing import Any

import torch

from ..bench import format_table, peak_rss_bytes

# column -> the name a table shows, with its unit or what it is relative to
COLUMN_NAMES = {
    "seconds": "time (s)", "max deviation": "max deviation (relative)", "rot_err": "rot_err (deg)",
    "trans_err": "trans_err (deg)", "ate": "ate (relative to extent)", "depth_rel": "depth error (relative)",
    "points_rel": "point error (relative to scale)", "ATE": "ATE (m)", "RPE_t": "RPE_t (m)", "RPE_r": "RPE_r (deg)",
    "Acc": "Acc (m)", "Comp": "Comp (m)", "Acc_med": "Acc_med (m)", "Comp_med": "Comp_med (m)",
}


def cell(value: Any) -> str:
    """A number as the README prints it: 4 significant digits, thousands grouped from 1,000 up
    (an int or a float alike, so "5,176" stands beside "10,352"), ``yes`` / ``no`` for booleans."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return f"{value:,.0f}" if abs(value) >= 1000 else f"{value:.4g}"
    return str(value)


def table(rows: list[dict[str, Any]], columns: list[str] | None = None) -> str:
    """``rows`` as a Markdown table with unit-bearing column names and README-style numbers."""
    columns = columns or list(dict.fromkeys(k for r in rows for k in r))
    shown = [{COLUMN_NAMES.get(c, c): cell(r[c]) if c in r else "" for c in columns} for r in rows]
    return format_table(shown, [COLUMN_NAMES.get(c, c) for c in columns])


def peak_memory(device: str) -> str:
    """The run's peak memory in words: the GPU's allocations on CUDA, else the process's resident memory."""
    if device.startswith("cuda"):
        return f"peak GPU memory {torch.cuda.max_memory_allocated(device) / 1e9:.2f} GB"
    return f"peak RSS {peak_rss_bytes() / 1e9:.2f} GB"
