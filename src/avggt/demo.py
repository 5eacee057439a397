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


def _pace(speedup: float) -> str:
    return f"{speedup:.2f}x as fast" if speedup >= 1 else f"{speedup:.2f}x (slower)"


def _trend(rows: list[dict], methods: list[str]) -> str:
    """Whether each method's speedup grew from frame count to frame count, as these rows show it."""
    grows = []
    for method in methods:
        speedups = [r["speedup"] for r in sorted((r for r in rows if r["method"] == method), key=lambda r: r["frames"])]
        grows.append(all(b > a for a, b in zip(speedups, speedups[1:])))
    if all(grows):
        return "The speedup grows with the frame count."
    if not any(grows):
        return "The speedup does not grow with the frame count in this run."
    up = ", ".join(m for m, g in zip(methods, grows) if g)
    flat = ", ".join(m for m, g in zip(methods, grows) if not g)
    return f"The speedup grows with the frame count for {up}, not for {flat}, in this run."


def demo_summary(rows: list[dict]) -> str:
    """What the table ``rows`` (:func:`run_demo`'s) shows, from its numbers alone: each
    method's speedup at each frame count, the largest first and its best method with the
    FLOPs' prediction; whether the speedup grows with the frame count (said only where it
    does); how far AVGGT's outputs moved."""
    avggt = [r for r in rows if r["method"] != "original"]
    counts = sorted({r["frames"] for r in avggt}, reverse=True)
    at = lambda S: sorted((r for r in avggt if r["frames"] == S), key=lambda r: -r["speedup"])  # noqa: E731
    best, *others = at(counts[0])
    said = (f"At {counts[0]} frames {best['method']} ran {best['speedup']:.2f}x as fast as the original" if best["speedup"] >= 1
            else f"At {counts[0]} frames {best['method']} ran slower than the original ({best['speedup']:.2f}x)")
    parts = [said + f" (its FLOPs predict {best['FLOP-predicted']:.2f}x)" + "".join(f", {r['method']} {_pace(r['speedup'])}" for r in others)]
    parts += [f"at {S} frames " + ", ".join(f"{r['method']} {_pace(r['speedup'])}" for r in at(S)) for S in counts[1:]]
    trend = f" {_trend(avggt, [r['method'] for r in at(counts[0])])}" if len(counts) > 1 else ""
    moved = max(avggt, key=lambda r: r["max deviation"])
    return (f"{'; '.join(parts)}.{trend} The final trunk tokens moved by at most {moved['max deviation']:.1e} of their "
            f"scale (largest relative deviation, {moved['method']} at {moved['frames']} frames).")
