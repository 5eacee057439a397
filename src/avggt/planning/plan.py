"""``plan`` and ``frames_that_fit``: the rows of a plan and the largest frame count that fits."""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Callable, Iterable

from torch import nn
from torch._subclasses.fake_tensor import FakeTensorMode

from ..adapters import registry
from ..config import sigma_to_strides
from ..inference import DTYPES
from ..modes import MEMORY_MODES, check_memory
from ..patch import patch_config, patch_model, unpatch_model
from .fake import planned_model
from .fit import PeakLines, exact_polynomial, sample_counts
from .targets import CUDA_OVERHEAD_GB, EFFICIENCY, parse_size, target
from .trace import forward_cost


def plan(
    model: str = registry.DEFAULT_FAMILY,
    frames: Iterable[int] = (300, 800, 2000),
    size: str | tuple[int, int] = "518x392",
    sigmas: Iterable[Any] = (2, 4, 9),
    dtype: str = "bf16",
    gpu: str | None = "h100",
    tflops: float | None = None,
    mem_gb: float | None = None,
    efficiency: float = EFFICIENCY,
    memory: str = "heads",
    t_early: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """One row per setting (the original model, then AVGGT(sigma) with the family's preset),
    all with the memory mode ``memory`` (a name of :data:`MEMORY_MODES`), and frame count:
    FLOPs (``FlopCounterMode``'s count, exact and in TFLOPs, and fvcore-style multiply-adds, half of it),
    predicted peak memory, predicted time, whether it fits the card, and the largest frame
    count that fits, to within 1% (a linear fit of the peak memory between two planned frame
    counts, checked by planning around it). ``gpu`` names a card of :data:`GPUS`; ``tflops``
    / ``mem_gb`` override its throughput and memory. Weights stay in float32 and ``dtype``
    runs under CUDA autocast's rules, as the upstream demos and ``avggt run`` run. ``t_early``
    sets the AVGGT rows' converted layers (``None``: the family preset's). The model is built
    once and patched per setting; each setting traces a few small frame counts and reads
    larger ones off the forms of :mod:`avggt.planning.fit` (the figures of tracing every count:
    FLOPs exactly, memory to a fraction of a percent).
    ``progress`` is called with a line before each traced forward."""
    registry.family(model)
    frames = sorted(set(frames))
    if not frames or any(not isinstance(f, int) or f < 1 for f in frames):
        raise ValueError(f"frames must be positive integers; got {frames!r}")
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(DTYPES)}; got {dtype!r}")
    if not 0 < efficiency <= 1:
        raise ValueError(f"efficiency must be in (0, 1]; got {efficiency!r}")
    check_memory(memory)
    sigmas = list(sigmas)
    for sigma in sigmas:
        sigma_to_strides(sigma)
    width, height = parse_size(size, registry.family(model).patch)
    card, peak_tflops, memory_gb = target(gpu, tflops, mem_gb, dtype)

    fake = FakeTensorMode()
    net, source = planned_model(model, fake)
    fixed_gb = _fixed_bytes(net) / 1e9

    avggt_settings = {} if t_early is None else dict(t_early=t_early)
    settings = [("original", dict(sigma=1, t_early=0))] + [(f"AVGGT({s})", dict(sigma=s, **avggt_settings)) for s in sigmas]
    rows = []
    for label, patch in settings:
        patch_model(net, **patch, memory=memory)
        costs = _Costs(net, fake, model, width, height, dtype, label, progress)
        planned = {S: fixed_gb + costs.peak(S) / 1e9 for S in frames}
        largest = _largest_fitting(lambda S: fixed_gb + costs.peak(S) / 1e9, planned, memory_gb)
        for S in frames:
            flops = costs.flops(S)
            rows.append({
                "model": model, "setting": label, "memory": memory, "exact": MEMORY_MODES[memory], "frames": S,
                "FLOPs": flops, "TFLOPs": flops / 1e12, "TMACs": flops / 2e12, "memory GB": planned[S],
                "seconds": flops / (peak_tflops * 1e12 * efficiency), "fits": planned[S] <= memory_gb,
                "max frames": largest, "gpu": card, "source": source,
            })
    unpatch_model(net)
    originals = {r["frames"]: r["TFLOPs"] for r in rows if r["setting"] == "original"}
    for r in rows:
        r["FLOP speedup"] = originals[r["frames"]] / r["TFLOPs"]
    return rows


@dataclass(frozen=True)
class _Traced:
    flops: int
    peak: int | None  # None: not measured
    segments: dict[tuple[str, str], int] | None  # PhasePeaks' peaks of each stretch of code; None: not kept


class _Costs:
    """FLOPs and peak bytes of ``net`` as patched now (one setting and memory mode, at one
    size and dtype) at any frame count: counts up to :func:`~.fit.sample_counts`' traced, each
    once (this setting's cache of traces), larger ones read off the FLOP polynomial through
    the three and the peak lines of each stretch of code (:class:`~.trace.PhasePeaks`' segments)
    through the larger two."""

    def __init__(self, net: nn.Module, fake: FakeTensorMode, family: str, width: int, height: int, dtype: str, label: str,
                 progress: Callable[[str], None] | None) -> None:
        self.net, self.fake, self.width, self.height, self.dtype = net, fake, width, height, dtype
        self.label, self.progress = label, progress
        self.samples = sample_counts(family, patch_config(net), width, height)
        self.traced: dict[int, _Traced] = {}
        self._flops: Callable[[int], Fraction] | None = None
        self._lines: PeakLines | None = None

    def _trace(self, frames: int, peak: bool = True, segments: bool = False) -> _Traced:
        """The FLOPs at ``frames``, and its peak bytes, and each segment's, where asked."""
        have = self.traced.get(frames)
        if have is not None and (have.peak is not None or not peak) and (have.segments is not None or not segments):
            return have
        if self.progress is not None:
            self.progress(f"{self.label}: tracing {frames} frames")
        found = {} if segments else None
        measured = peak or segments
        flops, most = forward_cost(self.net, self.fake, frames, self.width, self.height, self.dtype, peak=measured, segments=found)
        self.traced[frames] = _Traced(flops, most if measured else None, found)
        return self.traced[frames]

    def flops(self, frames: int) -> int:
        least, first, second = self.samples
        if frames <= second:
            return self._trace(frames).flops
        if self._flops is None:  # degree 2: three counts, the peak lines' two and the least
            a, b = self._sampled()
            self._flops = exact_polynomial({least: self._trace(least, peak=False).flops, first: a.flops, second: b.flops})
        value = self._flops(frames)  # not an integer: no polynomial of degree 2 after all, so the count is traced
        return int(value) if value.denominator == 1 else self._trace(frames).flops

    def peak(self, frames: int) -> float:
        _, first, second = self.samples
        if frames <= second:
            return self._trace(frames).peak
        if self._lines is None:
            a, b = self._sampled()
            self._lines = PeakLines.through(first, a.segments, second, b.segments)
        return self._lines.peak(frames)

    def _sampled(self) -> tuple[_Traced, _Traced]:
        return tuple(self._trace(S, segments=True) for S in self.samples[1:])


def frames_that_fit(
    model: str, budgets_gb: Iterable[float], sigma: Any = None, memory: str = "heads", size: str | tuple[int, int] = "518x392",
    dtype: str = "bf16", probe: tuple[int, int] = (32, 96),
) -> tuple[dict[float, int], float, str]:
    """For a table of many cards: the frame count of ``model`` (the original with
    ``sigma=None``, else AVGGT(sigma)) under ``memory`` whose planned memory reaches each of
    ``budgets_gb``; the planned MB a frame at large counts; the model's source sentence.
    The peak of each stretch of code (:class:`PhasePeaks`' segments) is a straight line
    through the two ``probe`` counts, and the memory at a count the largest of them
    (:func:`plan` checks its largest count by planning it)."""
    check_memory(memory)
    width, height = parse_size(size, registry.family(model).patch)
    fake = FakeTensorMode()
    net, source = planned_model(model, fake)
    fixed = _fixed_bytes(net)
    patch_model(net, **(dict(sigma=1, t_early=0) if sigma is None else dict(sigma=sigma)), memory=memory)
    found: list[dict[tuple[str, str], int]] = [{}, {}]
    for S, segments in zip(probe, found):
        forward_cost(net, fake, S, width, height, dtype, flops=False, segments=segments)
    lines = PeakLines.through(probe[0], found[0], probe[1], found[1])
    return {g: lines.reach(g * 1e9 - fixed) for g in budgets_gb}, lines.bytes_per_frame / 1e6, source


def _fixed_bytes(net: nn.Module) -> float:
    """What a plan adds to every forward's peak: the weights and buffers, and the CUDA context."""
    return sum(t.numel() * t.element_size() for t in (*net.parameters(), *net.buffers())) + CUDA_OVERHEAD_GB * 1e9


def _largest_fitting(memory_at: Callable[[int], float], planned: dict[int, float], budget_gb: float) -> int:
    """The largest frame count whose planned memory fits ``budget_gb`` (0 if none), to within
    1%: a linear fit through the two largest planned counts, then walked down until it fits
    and up while a step of 1% more still fits, planning each count it tries."""
    at = dict(planned)

    def memory(S: int) -> float:  # each count planned once
        if S not in at:
            at[S] = memory_at(S)
        return at[S]

    counts = sorted(planned)
    b = counts[-1]
    a = counts[-2] if len(counts) > 1 else (2 * b if b == 1 else b // 2)
    slope = (memory(b) - memory(a)) / (b - a)
    guess = max(1, int(b + (budget_gb - at[b]) / slope)) if slope > 0 else b
    while memory(guess) > budget_gb:
        if guess == 1:
            return 0
        guess = max(1, int(guess * 0.98))
    while memory(guess + max(1, guess // 100)) <= budget_gb:
        guess += max(1, guess // 100)
    return guess
