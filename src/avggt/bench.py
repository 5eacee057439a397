"""Measuring helpers shared by the demo, the CLI and the benchmarks: wall time, FLOPs, memory."""

from __future__ import annotations

import csv
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from torch.utils import flop_counter

@dataclass
class Measurement:
    """Median wall time over ``times``, FLOPs of one call and the output of the last call."""

    seconds: float
    times: list[float]
    flops: int
    output: Any
    peak_bytes: int | None = None


def synchronize(device: torch.device | str | None) -> None:
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def count_flops(fn: Callable[[], Any]) -> tuple[int, Any]:
    """FLOPs of one call of ``fn`` (matmuls, convolutions and attention), and its output."""
    with flop_counter.FlopCounterMode(display=False) as counter:
        out = fn()
    return counter.get_total_flops(), out


@torch.no_grad()
def measure(fn: Callable[[], Any], repeats: int = 3, device: torch.device | str | None = None) -> Measurement:
    """Count FLOPs on a first (warm-up, untimed) call, then time ``repeats`` calls."""
    flops, out = count_flops(fn)
    cuda = device is not None and torch.device(device).type == "cuda"
    if cuda:
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for _ in range(repeats):
        synchronize(device)
        start = time.perf_counter()
        out = fn()
        synchronize(device)
        times.append(time.perf_counter() - start)
    peak = torch.cuda.max_memory_allocated(device) if cuda else None
    return Measurement(statistics.median(times), times, flops, out, peak)


@torch.no_grad()
def measure_in_turns(
    setups: dict[str, Callable[[], Any]],
    call: Callable[[], Any],
    repeats: int = 1,
    device: torch.device | str | None = None,
    on_step: Callable[[], Any] | None = None,
) -> dict[str, Measurement]:
    """Compare settings of one model fairly: each setup (run before each of its calls) once
    under the FLOP counter (untimed: the counter changes which kernels run), then ``repeats``
    timed rounds in which the setups take turns, so that a drift of a shared machine's speed
    hits them alike. Median seconds per setup; ``on_step`` is called after every call."""
    flops, outputs, times = {}, {}, {name: [] for name in setups}
    for round_ in range(1 + repeats):
        for name, setup in setups.items():
            setup()
            if round_ == 0:
                flops[name], outputs[name] = count_flops(call)
            else:
                synchronize(device)
                start = time.perf_counter()
                call()
                synchronize(device)
                times[name].append(time.perf_counter() - start)
            if on_step is not None:
                on_step()
    return {name: Measurement(statistics.median(t), t, flops[name], outputs[name]) for name, t in times.items()}


def max_deviation(output: torch.Tensor, reference: torch.Tensor) -> float:
    """``max |output - reference| / max |reference|``: the largest change, in units of the reference scale."""
    reference = reference.double()
    return ((output.double() - reference).abs().max() / reference.abs().max()).item()


def format_table(rows: list[dict[str, Any]], columns: list[str] | None = None) -> str:
    """A Markdown table of ``rows`` (dicts), floats in 4 significant digits."""
    columns = columns or list(rows[0])

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    lines += ["| " + " | ".join(cell(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def write_rows(rows: list[dict[str, Any]], path: str | Path, columns: list[str] | None = None) -> list[Path]:
    """``rows`` as ``PATH.csv`` and ``PATH.md`` (columns: the union of the rows' keys by default)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = columns or list(dict.fromkeys(k for r in rows for k in r))
    written = [path.with_suffix(".csv"), path.with_suffix(".md")]
    with open(written[0], "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    written[1].write_text(format_table(rows, columns) + "\n")
    return written

