"""``avggt demo``: original vs AVGGT on a full-depth random-weight VGGT aggregator."""

from __future__ import annotations

from typing import Iterable

import torch
from huggingface_hub.utils import tqdm

from .bench import format_table, max_deviation, measure
from .patch import patch_model, unpatch_model
from .testing import Aggregator, random_images

COLUMNS = ["frames", "method", "seconds", "GFLOPs", "speedup", "FLOP-predicted", "max deviation"]


def run_demo(
    frames: Iterable[int] = (4, 8, 16),
    size: int = 224,
    full: bool = False,
    sigmas: Iterable[int] = (2, 4, 9),
    repeats: int = 1,
    seed: int = 0,
    progress: bool = True,
) -> list[dict]:
    """Time, FLOPs and final-token deviation of the original aggregator and of AVGGT(sigma)
    (VGGT preset) for each frame count. ``full`` uses VGGT's real width (1024, 16 heads);
    the default width 256 with 4 heads keeps the run short on a CPU."""
    torch.manual_seed(seed)
    width, heads = (1024, 16) if full else (256, 4)
    model = Aggregator(embed_dim=width, num_heads=heads, depth=24).eval().requires_grad_(False)
    frames, sigmas = list(frames), list(sigmas)
    rows = []
    steps = tqdm(total=len(frames) * (1 + len(sigmas)), desc="avggt demo", disable=not progress)
    for S in frames:
        images = random_images(1, S, size, size, seed=seed)
        run = lambda: model(images)[0][-1]  # noqa: E731 - the final tokens
        base = measure(run, repeats)
        steps.update()
        rows.append(_row(S, "original", base, base))
        for sigma in sigmas:
            patch_model(model, sigma=sigma)
            rows.append(_row(S, f"AVGGT({sigma})", measure(run, repeats), base))
            unpatch_model(model)
            steps.update()
    steps.close()
    return rows


def _row(frames: int, method: str, m, base) -> dict:
    return {
        "frames": frames,
        "method": method,
        "seconds": m.seconds,
        "GFLOPs": m.flops / 1e9,
        "speedup": base.seconds / m.seconds,
        "FLOP-predicted": base.flops / m.flops,
        "max deviation": max_deviation(m.output, base.output),
    }


def demo_table(rows: list[dict]) -> str:
    return format_table(rows, COLUMNS)
