"""``avggt demo``: original vs AVGGT on a full-depth random-weight VGGT aggregator."""

from __future__ import annotations

import statistics
import time
from typing import Iterable

import torch
from huggingface_hub.utils import tqdm

from .bench import count_flops, format_table, max_deviation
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

    Per frame count every method runs once under the FLOP counter (untimed: the counter
    changes which kernels run), then ``repeats`` timed rounds in which the methods take
    turns, so that a drift of the machine's speed hits them alike; times are medians.
    """
    torch.manual_seed(seed)
    width, heads = (1024, 16) if full else (256, 4)
    model = Aggregator(embed_dim=width, num_heads=heads, depth=24).eval().requires_grad_(False)
    frames, methods = list(frames), [None, *sigmas]
    rows = []
    steps = tqdm(total=len(frames) * len(methods) * (1 + repeats), desc="avggt demo", disable=not progress)
    with torch.no_grad():
        for S in frames:
            images = random_images(1, S, size, size, seed=seed)
            run = lambda: model(images)[0][-1]  # noqa: E731 - the final tokens
            times: dict = {m: [] for m in methods}
            flops, outputs = {}, {}
            for round_ in range(1 + repeats):
                for sigma in methods:
                    if sigma is None:
                        unpatch_model(model)
                    else:
                        patch_model(model, sigma=sigma)
                    if round_ == 0:
                        flops[sigma], outputs[sigma] = count_flops(run)
                    else:
                        start = time.perf_counter()
                        run()
                        times[sigma].append(time.perf_counter() - start)
                    steps.update()
            base = statistics.median(times[None])
            for sigma in methods:
                seconds = statistics.median(times[sigma])
                rows.append({
                    "frames": S, "method": "original" if sigma is None else f"AVGGT({sigma})", "seconds": seconds,
                    "GFLOPs": flops[sigma] / 1e9, "speedup": base / seconds, "FLOP-predicted": flops[None] / flops[sigma],
                    "max deviation": max_deviation(outputs[sigma], outputs[None]),
                })
    unpatch_model(model)
    steps.close()
    return rows


def demo_table(rows: list[dict]) -> str:
    return format_table(rows, COLUMNS)
