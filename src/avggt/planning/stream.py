"""Plan a stream of a causal model (StreamVGGT, STream3R in each of its modes): the cache a
frame leaves, and how many frames fit a card, upstream's cache against AVGGT's.

A few cached steps of the model on fake tensors give, from the tensors its caches hold after
each step, the bytes a frame adds (the trunk's and the camera head's), and from
:class:`~avggt.bench.PeakMemory` the bytes a step holds beyond them (one frame's
activations and heads, and the copies of a layer's cache while it attends), which grow
with the cache for upstream's copies. Each step's outputs go to host memory, as
:func:`avggt.stream` users move them. The frames that fit a card are those whose weights,
cache and largest step fit beside the CUDA context. A windowed mode's cache stops growing once
its window is full: it is stepped past that, and any number of frames fits where one step does.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch._subclasses.fake_tensor import FakeTensorMode

from ..adapters import registry
from ..bench import PeakMemory
from ..causal import cache_bytes
from ..patch import patch_model, unpatch_model
from .autocast import autocast_rules
from .fake import PositionBound, planned_model
from .targets import CUDA_OVERHEAD_GB, parse_size

STEPS = 4  # frame 0 (kept whole by default), then frames whose cache grows alike
CARDS_GB = (24.0, 80.0)


@dataclass(frozen=True)
class StreamCost:
    """Per stream of one setting: the weights' bytes; the trunk's and the camera head's cache
    bytes a frame adds (past frame 0); and the most bytes alive during a step (the cache,
    one frame's activations and heads, a layer's cache while it is copied), at the step of
    frame ``STEPS - 3`` and added per frame."""

    weights: int
    trunk_per_frame: float
    camera_per_frame: float
    peak: int
    peak_frames: int
    peak_per_frame: float
    held: int = 0  # the bytes both caches hold after the last step (a windowed cache's whole size)

    def frames_that_fit(self, memory_gb: float) -> float:
        """The most frames whose step fits ``memory_gb`` beside the weights and the CUDA context
        (``math.inf`` where the caches no longer grow: a windowed cache; what a step holds
        beyond them is then bounded too, the selections kept per frame at most 64)."""
        free = memory_gb * 1e9 - CUDA_OVERHEAD_GB * 1e9 - self.weights - self.peak
        if free < 0:
            return 0
        if self.trunk_per_frame + self.camera_per_frame <= 0:
            return math.inf
        return max(0, self.peak_frames + int(free // self.peak_per_frame))


def stream_cost(model: nn.Module, fake: FakeTensorMode, width: int, height: int, dtype: str = "bf16", device: str = "cuda",
                mode: str | None = None) -> StreamCost:
    """:class:`StreamCost` of ``model`` (built under ``fake``, patched or not) from :data:`STEPS`
    cached steps on fake ``width x height`` frames (past the window of ``mode``, one of the
    family's stream modes, where its cache keeps a window), under ``device``'s autocast rules.
    Each step's outputs are dropped (a stream moves them to host memory)."""
    adapter = registry.detect(model)
    fam = registry.family(adapter.family_of())
    options, steps = ({}, STEPS) if mode is None else ({"mode": mode}, STEPS + (fam.stream_modes[mode] or 0))
    trunk, camera = fam.stream_caches(model)
    sizes, peaks = [], []
    with fake, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*CUDA is not available.*")
        warnings.filterwarnings("ignore", message=".*torch.cuda.amp.autocast.*deprecated.*", category=FutureWarning)
        with torch.no_grad(), PositionBound(max(width, height)), autocast_rules(device, dtype), PeakMemory() as meter:
            for _ in range(steps):
                with meter.excluding():
                    images = torch.empty(1, 1, 3, height, width)
                meter.peak = meter.current
                out, trunk, camera = fam.stream_step(model, images, trunk, camera, **options)
                del out
                peaks.append(meter.peak)
                sizes.append((cache_bytes(trunk, used=True), cache_bytes(camera, used=True)))  # what frames leave; peaks count the rest
    first = steps - STEPS + 1  # frame 1, or the first frame past a window: every later frame is like it
    grow = steps - 1 - first
    return StreamCost(
        weights=sum(p.numel() * p.element_size() for p in model.parameters()),
        trunk_per_frame=(sizes[-1][0] - sizes[first][0]) / grow,
        camera_per_frame=(sizes[-1][1] - sizes[first][1]) / grow,
        peak=peaks[first], peak_frames=first + 1, peak_per_frame=(peaks[-1] - peaks[first]) / grow, held=sum(sizes[-1]),
    )


def _count(frames: float) -> int | str:
    return "any" if frames == math.inf else frames


def plan_stream(family: str, sigmas: list[int] | tuple[int, ...] = (4, 9), size: str | tuple[int, int] = "518x392",
                dtype: str = "bf16", memories_gb: tuple[float, ...] = CARDS_GB, memory: str = "heads",
                t_early: int | None = None) -> tuple[list[dict[str, Any]], str]:
    """One row for upstream's stream (the unpatched model) and one per sigma (``t_early``
    converted layers, by default the family preset's, in the memory mode ``memory``), for
    each of the family's stream modes: the cache a frame adds (and the whole cache where a
    window bounds it) and the frames that fit each card of ``memories_gb`` ("any" where the
    cache stops growing); and a sentence saying which model was planned."""
    fam = registry.family(family)
    if fam.stream_step is None:
        raise ValueError(f"a stream plan is of a causal model (StreamVGGT); {family} sees every frame at once")
    width, height = parse_size(size, fam.patch)
    fake = FakeTensorMode(allow_non_fake_inputs=True)
    model, what = planned_model(family, fake)
    rows = []
    for mode in fam.stream_modes or [None]:
        for sigma in [None, *sigmas]:
            if sigma is None:
                unpatch_model(model)
            else:
                patch_model(model, sigma=sigma, memory=memory, t_early=t_early)
            cost = stream_cost(model, fake, width, height, dtype, mode=mode)
            row = {} if mode is None else {"mode": mode}
            row.update({"method": "upstream" if sigma is None else f"AVGGT({sigma})",
                        "cache MB/frame": (cost.trunk_per_frame + cost.camera_per_frame) / 1e6,
                        "trunk cache MB/frame": cost.trunk_per_frame / 1e6})
            if fam.stream_modes:
                row["cache MB at most"] = cost.held / 1e6 if fam.stream_modes[mode] else "grows"
            row.update({"weights GB": cost.weights / 1e9,
                        "GB at 1,000 frames": (cost.weights + cost.peak + (1000 - cost.peak_frames) * cost.peak_per_frame) / 1e9 + CUDA_OVERHEAD_GB})
            row.update({f"frames on {m:g} GB": _count(cost.frames_that_fit(m)) for m in memories_gb})
            rows.append(row)
    unpatch_model(model)
    return rows, what
