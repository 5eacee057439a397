"""``avggt demo``: original vs AVGGT on a full-depth random-weight VGGT aggregator."""

from __future__ import annotations

import sys
from typing import Iterable

import torch
from tqdm import tqdm

from .bench import format_table, max_deviation, measure_in_turns
from .patch import patch_model, unpatch_model
from .testing import Aggregator, random_images

COLUMNS = ["frames", "method", "seconds", "GFLOPs", "speedup", "FLOP-predicted", "max deviation"]


def run_demo(
    frames: Iterable[int] = (4, 8, 16, 32),
    size: int = 196,
    full: bool = False,
    sigmas: Iterable[int] = (2, 4, 9),
    repeats: int = 1,
    seed: int = 0,
    progress: bool = True,
) -> list[dict]:
    """Time, FLOPs and final-token deviation of the original aggregator and of AVGGT(sigma)
    (VGGT preset) for each frame count. ``full`` uses VGGT's real width (1024, 16 heads);
    the default width 256 with 4 heads keeps the run short on a CPU.

    Methods are timed in turns (:func:`avggt.bench.measure_in_turns`), ``repeats`` rounds
    after an untimed FLOP-counting one.
    """
    torch.manual_seed(seed)
    width, heads = (1024, 16) if full else (256, 4)
    model = Aggregator(embed_dim=width, num_heads=heads, depth=24).eval().requires_grad_(False)
    frames, sigmas = list(frames), list(sigmas)
    rows = []
    steps = tqdm(total=len(frames) * (1 + len(sigmas)) * (1 + repeats), desc="avggt demo", disable=not progress, file=sys.stderr)
    setups = {"original": lambda: unpatch_model(model)}
    setups.update({f"AVGGT({sigma})": lambda sigma=sigma: patch_model(model, sigma=sigma) for sigma in sigmas})
    for S in frames:
        images = random_images(1, S, size, size, seed=seed)
        found = measure_in_turns(setups, lambda: model(images)[0][-1], repeats, on_step=steps.update)
        base = found["original"]
        for method, m in found.items():
            rows.append({
                "frames": S, "method": method, "seconds": m.seconds, "GFLOPs": m.flops / 1e9,
                "speedup": base.seconds / m.seconds, "FLOP-predicted": base.flops / m.flops,
                "max deviation": max_deviation(m.output, base.output),
            })
    unpatch_model(model)
    steps.close()
    return rows


def demo_table(rows: list[dict]) -> str:
    return format_table(rows, COLUMNS)
