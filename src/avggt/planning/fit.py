"""What a plan reads off a few small traced forwards instead of tracing each frame count.

With the layout fixed (model, image size, setting, memory mode) and every part that runs
frames or tokens a chunk at a time running more than one chunk (a part that fits one chunk
runs other code: VGGT's DPT heads skip their chunk loop at 8 frames or fewer, avggt streams
q / k / v only past ``chunk_tokens`` tokens):

- a forward's FLOPs are a polynomial of degree 2 in the frame count ``S`` (DESIGN.md
  section 4): per-frame work linear, dense attention quadratic in the ``S * P`` tokens,
  SGA linear in them times the kept keys, which are affine in ``S`` (every frame's
  specials, a fixed number of patches a subsampled frame, a first frame kept whole); work
  done in chunks of rows adds up to the same;
- the peak bytes of each stretch of a module's own code (:class:`~.trace.PhasePeaks`'
  segments) are a line in ``S``: whole-sequence tensors plus one chunk's transients, exact
  through counts that are whole numbers of every chunk.

:func:`sample_counts` picks the counts to trace."""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Callable, Hashable

from ..adapters import registry
from ..config import AVGGTConfig


def sample_counts(family: str, config: AVGGTConfig, width: int, height: int) -> tuple[int, int, int]:
    """Three frame counts to trace for the fits (VGGT at 518 x 392: 9, 16 and 24). The first
    is the smallest at which every part that chunks frames (upstream's
    :attr:`~avggt.adapters.Family.frame_chunk`, avggt's ``chunk_frames``) or tokens (avggt's
    ``chunk_tokens``) runs more than one chunk, the code it runs at any larger count: the
    FLOP polynomial's third point. The other two, the peak lines', are whole multiples of
    every frame chunk, at least two of each and two of ``chunk_tokens`` tokens, the second
    one chunk more than the first."""
    fam = registry.family(family)
    patches = (width // fam.patch) * (height // fam.patch)  # a frame's tokens, the specials left out: a bound from below
    least = max(fam.frame_chunk, config.chunk_frames, config.chunk_tokens // patches) + 1
    step = math.lcm(fam.frame_chunk or 1, config.chunk_frames)
    first = -(-max(2 * step, -(-2 * config.chunk_tokens // patches), least + 1) // step) * step
    return least, first, first + step


def exact_polynomial(points: dict[int, int]) -> Callable[[int], Fraction]:
    """The polynomial of degree ``len(points) - 1`` through ``points`` (frame count: FLOPs),
    evaluated exactly (Lagrange's form in fractions)."""

    def at(frames: int) -> Fraction:
        total = Fraction(0)
        for x, y in points.items():
            term = Fraction(y)
            for other in points:
                if other != x:
                    term *= Fraction(frames - other, x - other)
            total += term
        return total

    return at


@dataclass(frozen=True)
class PeakLines:
    """The peak bytes of each part of a forward (:class:`~.trace.PhasePeaks`' segments) as a
    line in the frame count, through two traced counts; the peak at a count is the largest of
    the lines (which part holds the peak changes with the count: VGGT's heads at 100 frames,
    its trunk at 1,000)."""

    frames: int  # the first traced count
    start: dict[Hashable, int]  # each part's peak there
    slope: dict[Hashable, float]  # and its bytes a frame

    @classmethod
    def through(cls, a: int, parts_a: dict[Hashable, int], b: int, parts_b: dict[Hashable, int]) -> PeakLines:
        """The lines through the parts' peaks at ``a`` and ``b`` frames (parts seen at both)."""
        both = parts_a.keys() & parts_b.keys()
        return cls(a, {p: parts_a[p] for p in both}, {p: (parts_b[p] - parts_a[p]) / (b - a) for p in both})

    def peak(self, frames: int) -> float:
        """The planned peak bytes at ``frames``."""
        return max(start + self.slope[p] * (frames - self.frames) for p, start in self.start.items())

    def reach(self, budget: float) -> int:
        """The largest frame count whose planned peak is at most ``budget`` bytes (0 if none)."""
        reach = [self.frames + (budget - start) / self.slope[p] if self.slope[p] > 0 else (math.inf if start <= budget else 0)
                 for p, start in self.start.items()]
        return max(0, int(min(reach)))

    @property
    def bytes_per_frame(self) -> float:
        """The steepest line's bytes a frame: what a frame adds at large counts."""
        return max(self.slope.values())
