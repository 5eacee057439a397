"""Measuring helpers shared by the demo, the CLI and the benchmarks: wall time, FLOPs, memory."""

from __future__ import annotations

import contextlib
import csv
import statistics
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import torch
from torch.utils import flop_counter
from torch.utils._python_dispatch import TorchDispatchMode

from . import results


@dataclass
class Measurement:
    """Median wall time over ``times``, FLOPs of one call and the output of the last call."""

    seconds: float
    times: list[float]
    flops: int
    output: Any
    peak_bytes: int | None = None


class PeakMemory(TorchDispatchMode):
    """Bytes of the tensor storages created while active that are still alive (a weak
    reference sees each one freed), and ``peak``, the most alive at once: the activation
    memory of a forward, weights and inputs made before it left out. Runs on real, meta
    and fake tensors alike, so a forward on fake tensors predicts a real one's memory.
    Only op outputs are seen, not a kernel's internal workspace.

    torch's ``MemTracker`` (``torch.distributed._tools``) rescans every live tensor at each
    op, about 10 s for one forward of a full-size VGGT where this takes under 1 s, and
    counts the output of CPU scaled-dot-product attention twice (a real run allocates it
    once: measured with the peak RSS).
    """

    def __init__(self) -> None:
        super().__init__()
        self.current = self.peak = 0
        self._live: dict[int, int] = {}
        self._counting = True

    @contextlib.contextmanager
    def excluding(self) -> Iterator[None]:
        """Storages created inside are not counted (the planner's stand-in for host memory)."""
        self._counting, before = False, self._counting
        try:
            yield
        finally:
            self._counting = before

    def _free(self, key: int) -> None:
        self.current -= self._live.pop(key)

    def _record(self, args: tuple, kwargs: dict, out: Any) -> None:
        """Count the storages an op's outputs ``out`` hold that are new: not alive already,
        not an input's (a view of a weight, say, or an in-place result, shares it)."""
        if not self._counting:
            return
        shared = None
        for t in _tensors(out if isinstance(out, (tuple, list)) else (out,)):
            storage = t.untyped_storage()
            key = id(storage)
            if key in self._live:
                continue
            if shared is None:
                shared = {id(a.untyped_storage()) for a in _tensors((*args, *kwargs.values()))}
            if key not in shared:
                self._live[key] = storage.nbytes()
                self.current += storage.nbytes()
                weakref.finalize(storage, self._free, key)
        self.peak = max(self.peak, self.current)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        self._record(args, kwargs, out)
        return out


def _tensors(values: Iterable[Any]) -> Iterator[torch.Tensor]:
    """The tensors among an aten op's arguments or outputs: each one a tensor or a list of
    them (``Tensor[]``, ``Tensor?[]``), as their schemas have them; a pytree walk costs more."""
    for value in values:
        if isinstance(value, torch.Tensor):
            yield value
        elif isinstance(value, (tuple, list)):
            yield from (t for t in value if isinstance(t, torch.Tensor))


def peak_rss_bytes() -> int:
    """This process's peak resident memory. Linux's ``VmHWM`` where it exists: unlike
    ``getrusage``'s ``ru_maxrss``, which a process started by ``exec`` inherits from the
    process that forked it, it counts only this process's own memory."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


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
    calls: dict[str, Callable[[], Any]] | None = None,
    count: bool = True,
) -> dict[str, Measurement]:
    """Compare settings of one model fairly: each setup (run before each of its calls) once
    under the FLOP counter (untimed: the counter changes which kernels run; ``count=False``
    skips it, the FLOPs then 0 and the output the last timed call's), then ``repeats`` timed
    rounds in which the setups take turns, so that a drift of a shared machine's speed hits
    them alike; CUDA work is synchronized before each clock is read. ``calls`` may give a
    setup its own callable in place of ``call`` (a compiled model, say). Median seconds per
    setup; ``on_step`` is called after every call."""
    flops, outputs, times = {}, {}, {name: [] for name in setups}
    for round_ in range(int(count) + repeats):
        for name, setup in setups.items():
            setup()
            run = (calls or {}).get(name, call)
            if count and round_ == 0:
                flops[name], outputs[name] = count_flops(run)
            else:
                synchronize(device)
                start = time.perf_counter()
                out = run()
                synchronize(device)
                times[name].append(time.perf_counter() - start)
                if not count:
                    outputs[name] = out
            if on_step is not None:
                on_step()
    return {name: Measurement(statistics.median(t), t, flops.get(name, 0), outputs[name]) for name, t in times.items()}


def round_speedups(base: Measurement, new: Measurement) -> list[float]:
    """``base``'s time over ``new``'s in each round of :func:`measure_in_turns` (the rounds'
    spread says how far a busy machine moved the median's speedup)."""
    return [b / n for b, n in zip(base.times, new.times)]


def max_deviation(output: torch.Tensor, reference: torch.Tensor) -> float:
    """``max |output - reference| / max |reference|``: the largest change, in units of the reference scale."""
    reference = reference.double()
    return ((output.double() - reference).abs().max() / reference.abs().max()).item()


def _kinds(values: torch.Tensor) -> str:
    kinds = [name for name, hit in (("+inf", values == float("inf")), ("-inf", values == float("-inf")), ("nan", values.isnan()))
             if hit.any()]
    return "/".join(kinds)


def describe_deviation(output: torch.Tensor, reference: torch.Tensor) -> float | str:
    """:func:`max_deviation` where every value is finite; otherwise a sentence that says
    where the non-finite values are (never a bare ``nan``): "both +inf at the same 6 places",
    or how many each side has, and the deviation over the values finite in both."""
    out, ref = output.detach().double().cpu(), reference.detach().double().cpu()
    if ref.numel() == 0:
        return "empty"
    bad_out, bad_ref = ~torch.isfinite(out), ~torch.isfinite(ref)
    both = ~bad_out & ~bad_ref
    finite = worst = None
    if both.any():
        scale = ref[both].abs().max()
        worst = (out[both] - ref[both]).abs().max()
        finite = (worst / scale).item() if scale > 0 else None
    if not (bad_out.any() or bad_ref.any()):
        return finite if finite is not None else f"reference all zero; max |difference| {worst.item():.4g}"
    same = torch.equal(bad_out, bad_ref) and torch.equal(out[bad_out].nan_to_num(0.5), ref[bad_ref].nan_to_num(0.5))
    if same:
        text = f"both {_kinds(out[bad_out])} at the same {int(bad_out.sum())} places"
    else:
        text = (f"{int(bad_out.sum())} non-finite in output ({_kinds(out[bad_out]) or 'none'}), "
                f"{int(bad_ref.sum())} in reference ({_kinds(ref[bad_ref]) or 'none'})")
    if not both.any():
        return text + "; no value finite in both"
    if finite is None:
        return text + f"; reference zero where both are finite, max |difference| {worst.item():.4g}"
    return text + f"; {finite:.4g} over the {int(both.sum())} finite in both"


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
    with results.atomic_output(written[0]) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    results.write_text(written[1], format_table(rows, columns) + "\n")
    return written

