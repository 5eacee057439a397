"""Plan a run before it starts: FLOPs, peak memory and time for any frame count and sigma.

The model runs one forward per setting on fake tensors (``FakeTensorMode``): every shape,
FLOP and allocation is that of a real run, but no weight or activation is allocated, so
VGGT-1B at 5,000 frames is planned in a second on a laptop. FLOPs come from
``FlopCounterMode``; memory from :class:`avggt.bench.PeakMemory` (the weights, plus the
most activation bytes alive at once, plus a fixed allowance for the CUDA context); time
from the FLOPs at a fraction of the card's peak throughput.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import torch
from torch import nn
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.utils.flop_counter import FlopCounterMode

from .bench import PeakMemory
from .config import sigma_to_strides
from .inference import DTYPES
from .patch import patch_model


@dataclass(frozen=True)
class GPU:
    name: str
    tflops: dict[str, float]  # dense peak per dtype: bf16 / fp16 on tensor cores, fp32 without TF32
    memory_gb: float


GPUS = {
    "h100": GPU("NVIDIA H100 SXM 80 GB", {"bf16": 989.0, "fp16": 989.0, "fp32": 67.0}, 80.0),
    "h200": GPU("NVIDIA H200 141 GB", {"bf16": 989.0, "fp16": 989.0, "fp32": 67.0}, 141.0),
    "a100": GPU("NVIDIA A100 80 GB", {"bf16": 312.0, "fp16": 312.0, "fp32": 19.5}, 80.0),
    "a100-40gb": GPU("NVIDIA A100 40 GB", {"bf16": 312.0, "fp16": 312.0, "fp32": 19.5}, 40.0),
    "l40s": GPU("NVIDIA L40S 48 GB", {"bf16": 362.0, "fp16": 362.0, "fp32": 91.6}, 48.0),
    "rtx4090": GPU("NVIDIA GeForce RTX 4090 24 GB", {"bf16": 165.2, "fp16": 165.2, "fp32": 82.6}, 24.0),
}
# Share of the peak a forward reaches: the paper's original VGGT at 800 frames of 518 x 392
# (397 s on an A100 in bf16) against the 69.9 PFLOP planned here for the stand-in at
# VGGT-1B's size: 69.9e15 / (312e12 * 397) = 0.56.
EFFICIENCY = 0.56
CUDA_OVERHEAD_GB = 1.0  # CUDA context, cuBLAS / cuDNN workspaces and allocator slack

# The stand-ins at the released models' sizes: VGGT-1B (DINOv2 ViT-L encoder, 24 + 24 blocks
# of 1024 wide, 16 heads) and pi3 / Pi3X (the same encoder, 36 decoder blocks of 1024, and
# three head decoders of 5 blocks).
STAND_IN_SIZES = {
    "vggt": dict(embed_dim=1024, num_heads=16, encoder_depth=24),
    "pi3": dict(embed_dim=1024, num_heads=16, enc_depth=24, head_depth=5),
    "pi3x": dict(embed_dim=1024, num_heads=16, enc_depth=24, head_depth=5),
}


def parse_size(size: str | tuple[int, int]) -> tuple[int, int]:
    """``"518x392"`` (width x height) or ``(width, height)`` -> ``(width, height)``, both multiples of 14."""
    try:
        width, height = (int(v) for v in (size.lower().split("x") if isinstance(size, str) else size))
    except (ValueError, TypeError):
        raise ValueError(f"size must be WIDTHxHEIGHT such as 518x392; got {size!r}") from None
    if width <= 0 or height <= 0 or width % 14 or height % 14:
        raise ValueError(f"size must be WIDTHxHEIGHT with both sides positive multiples of 14 (the patch size), such as 518x392; got {size!r}")
    return width, height


def planned_model(family: str, fake: FakeTensorMode) -> tuple[nn.Module, str]:
    """The installed upstream class of ``family`` built on fake tensors, else the stand-in at
    the released model's size; and a sentence saying which."""
    from . import testing
    from .io import model_class

    try:
        cls = model_class(family)
        with fake:
            return cls().eval(), f"upstream {cls.__module__}.{cls.__name__}"
    except ImportError as err:
        why = str(err).split(";")[0]
    with fake:
        model = testing.build(family, **STAND_IN_SIZES[family])
    heads = "pi3's head decoders with linear heads" if family != "vggt" else "linear heads in place of the DPT and camera heads"
    return model, f"avggt's stand-in {family} at the released model's size ({why}): encoder and trunk as upstream's, {heads}"


def _target(gpu: str | None, tflops: float | None, mem_gb: float | None, dtype: str) -> tuple[str, float, float]:
    if gpu is not None and gpu not in GPUS:
        raise ValueError(f"gpu must be one of {', '.join(GPUS)} (or give tflops and mem_gb); got {gpu!r}")
    card = GPUS[gpu or "h100"]
    for name, value in (("tflops", tflops), ("mem_gb", mem_gb)):
        if value is not None and not value > 0:
            raise ValueError(f"{name} must be a positive number; got {value!r}")
    label = card.name if tflops is None and mem_gb is None else f"{card.name}, overridden"
    return label, card.tflops[dtype] if tflops is None else tflops, card.memory_gb if mem_gb is None else mem_gb


def forward_cost(model: nn.Module, fake: FakeTensorMode, frames: int, width: int, height: int, dtype: str = "fp32") -> tuple[int, int]:
    """FLOPs and peak activation bytes of one forward of ``model`` (built under ``fake``) on
    one scene of ``frames`` fake ``width x height`` images, under autocast for bf16 / fp16."""
    autocast = torch.autocast("cpu", dtype=DTYPES[dtype]) if dtype != "fp32" else contextlib.nullcontext()
    with fake:
        images = torch.empty(1, frames, 3, height, width)
        with torch.no_grad(), autocast, FlopCounterMode(display=False) as flops, PeakMemory() as memory:
            model(images)
    return flops.get_total_flops(), memory.peak


def plan(
    model: str = "vggt",
    frames: Iterable[int] = (300, 800, 2000),
    size: str | tuple[int, int] = "518x392",
    sigmas: Iterable[Any] = (2, 4, 9),
    dtype: str = "bf16",
    gpu: str | None = "h100",
    tflops: float | None = None,
    mem_gb: float | None = None,
    efficiency: float = EFFICIENCY,
    keep_intermediates: str = "heads",
) -> list[dict[str, Any]]:
    """One row per setting (the original model, then AVGGT(sigma) with the family's preset)
    and frame count: FLOPs (``FlopCounterMode``'s count, and fvcore-style multiply-adds,
    half of it), predicted peak memory, predicted time, whether it fits the card, and the
    largest frame count that fits, to within 1% (a linear fit of the peak memory between
    two planned frame counts, checked by planning around it). ``gpu`` names a card of :data:`GPUS`;
    ``tflops`` / ``mem_gb`` override its throughput and memory. Weights stay in float32 and
    ``dtype`` runs under autocast, as the upstream demos run."""
    if model not in STAND_IN_SIZES:
        raise ValueError(f"model must be one of {', '.join(STAND_IN_SIZES)}; got {model!r}")
    frames = sorted(set(frames))
    if not frames or any(not isinstance(f, int) or f < 1 for f in frames):
        raise ValueError(f"frames must be positive integers; got {frames!r}")
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(DTYPES)}; got {dtype!r}")
    if not 0 < efficiency <= 1:
        raise ValueError(f"efficiency must be in (0, 1]; got {efficiency!r}")
    sigmas = list(sigmas)
    for sigma in sigmas:
        sigma_to_strides(sigma)
    width, height = parse_size(size)
    card, peak_tflops, memory_gb = _target(gpu, tflops, mem_gb, dtype)

    fake = FakeTensorMode()
    net, source = planned_model(model, fake)
    weight_bytes = sum(t.numel() * t.element_size() for t in (*net.parameters(), *net.buffers()))
    fixed_gb = weight_bytes / 1e9 + CUDA_OVERHEAD_GB

    settings: list[tuple[str, dict[str, Any] | None]] = [("original", None)]
    settings += [(f"AVGGT({s})", dict(sigma=s, keep_intermediates=keep_intermediates)) for s in sigmas]
    rows = []
    for label, patch in settings:
        if patch is not None:
            patch_model(net, **patch)
        found = {S: forward_cost(net, fake, S, width, height, dtype) for S in frames}
        memory = {S: fixed_gb + peak / 1e9 for S, (_, peak) in found.items()}
        largest = _largest_fitting(lambda S: fixed_gb + forward_cost(net, fake, S, width, height, dtype)[1] / 1e9, memory, memory_gb)
        for S, (flops, _) in found.items():
            rows.append({
                "model": model, "setting": label, "frames": S, "TFLOPs": flops / 1e12, "TMACs": flops / 2e12,
                "memory GB": memory[S], "seconds": flops / (peak_tflops * 1e12 * efficiency),
                "fits": memory[S] <= memory_gb, "max frames": largest, "gpu": card, "source": source,
            })
    originals = {r["frames"]: r["TFLOPs"] for r in rows if r["setting"] == "original"}
    for r in rows:
        r["FLOP speedup"] = originals[r["frames"]] / r["TFLOPs"]
    return rows


def _largest_fitting(memory_at: Callable[[int], float], planned: dict[int, float], budget_gb: float) -> int:
    """The largest frame count whose planned memory fits ``budget_gb`` (0 if none), to within
    1%: a linear fit through the two largest planned counts, then walked down until it fits
    and up while a step of 1% more still fits, planning each count it tries."""
    counts = sorted(planned)
    b = counts[-1]
    a = counts[-2] if len(counts) > 1 else (2 * b if b == 1 else b // 2)
    at = {**planned, a: planned[a] if a in planned else memory_at(a)}
    slope = (at[b] - at[a]) / (b - a)
    guess = max(1, int(b + (budget_gb - at[b]) / slope)) if slope > 0 else b
    while memory_at(guess) > budget_gb:
        if guess == 1:
            return 0
        guess = max(1, int(guess * 0.98))
    while memory_at(guess + max(1, guess // 100)) <= budget_gb:
        guess += max(1, guess // 100)
    return guess
