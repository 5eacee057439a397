"""The cards a plan targets: dense peak throughput per dtype, memory, the share of the peak a
forward reaches, and the image size a plan takes."""

from __future__ import annotations

from dataclasses import dataclass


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

def parse_size(size: str | tuple[int, int], patch: int = 14) -> tuple[int, int]:
    """``"518x392"`` (width x height) or ``(width, height)`` -> ``(width, height)``, both multiples of ``patch``."""
    try:
        width, height = (int(v) for v in (size.lower().split("x") if isinstance(size, str) else size))
    except (ValueError, TypeError):
        raise ValueError(f"size must be WIDTHxHEIGHT such as 518x392; got {size!r}") from None
    if width <= 0 or height <= 0 or width % patch or height % patch:
        raise ValueError(f"size must be WIDTHxHEIGHT with both sides positive multiples of {patch} (the patch size), "
                         f"such as {518 // patch * patch}x{392 // patch * patch}; got {size!r}")
    return width, height


def target(gpu: str | None, tflops: float | None, mem_gb: float | None, dtype: str) -> tuple[str, float, float]:
    if gpu is not None and gpu not in GPUS:
        raise ValueError(f"gpu must be one of {', '.join(GPUS)} (or give tflops and mem_gb); got {gpu!r}")
    card = GPUS[gpu or "h100"]
    for name, value in (("tflops", tflops), ("mem_gb", mem_gb)):
        if value is not None and not value > 0:
            raise ValueError(f"{name} must be a positive number; got {value!r}")
    peak = card.tflops[dtype] if tflops is None else tflops
    memory = card.memory_gb if mem_gb is None else mem_gb
    if tflops is None and mem_gb is None:
        return card.name, peak, memory
    return f"{card.name} with {memory:g} GB and {peak:g} TFLOPs in {dtype} (given)", peak, memory
