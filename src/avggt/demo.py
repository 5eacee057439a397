"""``avggt demo``: original vs AVGGT on a full-depth random-weight VGGT aggregator."""

from __future__ import annotations

import sys
import time
from typing import Callable, Iterable

import torch
from tqdm import tqdm

from .bench import max_deviation, measure_in_turns
from .patch import patch_model, unpatch_model
from .testing import Aggregator, random_images

COLUMNS = ["frames", "method", "seconds", "GFLOPs", "speedup", "FLOP-predicted", "max deviation"]


FRAMES, SIGMAS, REPEATS = (8, 32), (4, 9), 2  # the default run: under 3 minutes on 2 idle cores


def _progress(total: int, bar: bool) -> tuple[Callable[[], None], Callable[[], None]]:
    """``(step, close)``: a bar on a terminal, else a line on stderr at most every 10 seconds."""
    if bar:
        steps = tqdm(total=total, desc="avggt demo", file=sys.stderr)
        return steps.update, steps.close
    done, last = [0], [time.monotonic()]

    def step() -> None:
        done[0] += 1
        if time.monotonic() - last[0] >= 10 or done[0] == total:
            print(f"avggt demo: {done[0]} of {total} forwards", file=sys.stderr, flush=True)
            last[0] = time.monotonic()

    return step, lambda: None


def run_demo(
    frames: Iterable[int] = FRAMES,
    size: int = 196,
    full: bool = False,
    sigmas: Iterable[int] = SIGMAS,
    repeats: int = REPEATS,
    seed: int = 0,
    progress: bool | None = True,
) -> list[dict]:
    """Time, FLOPs and final-token deviation of the original aggregator and of AVGGT(sigma)
    (VGGT preset) for each frame count. ``full`` uses VGGT's real width (1024, 16 heads);
    the default width 256 with 4 heads keeps the run short on a CPU.

    Methods are timed in turns (:func:`avggt.bench.measure_in_turns`), ``repeats`` rounds
    after an untimed FLOP-counting one. ``progress``: a bar (True), a line now and then
    (False, for a stderr that is no terminal), nothing (None).
    """
    torch.manual_seed(seed)
    width, heads = (1024, 16) if full else (256, 4)
    model = Aggregator(embed_dim=width, num_heads=heads, depth=24).eval().requires_grad_(False)
    frames, sigmas = list(frames), list(sigmas)
    rows = []
    total = len(frames) * (1 + len(sigmas)) * (1 + repeats)
    step, close = _progress(total, bool(progress)) if progress is not None else (lambda: None, lambda: None)
    setups = {"original": lambda: unpatch_model(model)}
    setups.update({f"AVGGT({sigma})": lambda sigma=sigma: patch_model(model, sigma=sigma) for sigma in sigmas})
    for S in frames:
        images = random_images(1, S, size, size, seed=seed)
        found = measure_in_turns(setups, lambda: model(images)[0][-1], repeats, on_step=step)
        base = found["original"]
        for method, m in found.items():
            rows.append({
                "frames": S, "method": method, "seconds": m.seconds, "GFLOPs": m.flops / 1e9,
                "speedup": base.seconds / m.seconds, "FLOP-predicted": base.flops / m.flops,
                "max deviation": max_deviation(m.output, base.output),
            })
    unpatch_model(model)
    close()
    return rows


def demo_summary(rows: list[dict]) -> str:
    """Two sentences: how much faster AVGGT ran at the largest frame count (and the smallest),
    and how far its outputs moved."""
    most, least = max(r["frames"] for r in rows), min(r["frames"] for r in rows)
    avggt = [r for r in rows if r["method"] != "original"]
    at = lambda S: sorted((r for r in avggt if r["frames"] == S), key=lambda r: -r["speedup"])  # noqa: E731
    best = at(most)[0]
    others = "; ".join(f"{r['method']} {r['speedup']:.2f}x" for r in at(most)[1:])
    small = f", and at {least} frames {at(least)[0]['speedup']:.2f}x" if least != most else ""
    moved = max(avggt, key=lambda r: r["max deviation"])
    return (f"At {most} frames {best['method']} ran {best['speedup']:.2f}x as fast as the original (its FLOPs predict "
            f"{best['FLOP-predicted']:.2f}x){'; ' + others if others else ''}{small}: the saving grows with the frame count. "
            f"The final trunk tokens moved by at most {moved['max deviation']:.1e} of their scale (largest relative "
            f"deviation, {moved['method']} at {moved['frames']} frames).")
