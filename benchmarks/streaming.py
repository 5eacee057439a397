"""StreamVGGT a frame a step on CPU: each step's time and the cache it leaves, against the
frame index, upstream's stream and AVGGT's in turns in one run (one frame of each, then the
next), on a narrow stand-in (the trunk at its released depth, 24 + 24 blocks).

Upstream's cache holds every token of every global layer and is normed and rotated again
at every step, so its step time grows with every cached key; AVGGT's holds the kept keys of
the subsampled layers only. Prints a table at the frames asked for (each time the median of
the steps around it) and the ratio of the last to the first, and writes CSV, Markdown and a
PNG plot (with matplotlib).

    python benchmarks/streaming.py                       # 1,000 frames, 112 x 112, sigma 9
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

import avggt
from avggt.adapters.registry import family
from avggt.bench import format_table, write_rows
from avggt.causal import cache_bytes
from avggt.testing import build, random_images


def run(frames: int, size: int, width: int, heads: int, sigma: int, seed: int = 0) -> dict[str, list[tuple[float, int]]]:
    """``{method: [(seconds, trunk cache bytes) for each frame]}``, the two methods stepped in turns."""
    torch.manual_seed(seed)
    models = {"upstream": build("streamvggt", embed_dim=width, num_heads=heads)}
    models["AVGGT"] = build("streamvggt", embed_dim=width, num_heads=heads)
    models["AVGGT"].load_state_dict(models["upstream"].state_dict())
    avggt.patch_model(models["AVGGT"], sigma=sigma)
    step = family("streamvggt").stream_step
    caches = {name: ([None] * 24, [None] * model.camera_head.trunk_depth) for name, model in models.items()}
    found: dict[str, list[tuple[float, int]]] = {name: [] for name in models}
    with torch.no_grad():
        for t in range(frames):
            image = random_images(1, 1, size, size, seed=t)
            for name, model in models.items():
                start = time.perf_counter()
                _, trunk, camera = step(model, image, *caches[name])
                found[name].append((time.perf_counter() - start, cache_bytes(trunk)))
                caches[name] = (trunk, camera)
    return found


def median_around(times: list[float], frame: int, window: int) -> float:
    """The median step time of the frames ``frame - window .. frame + window`` that ran."""
    chosen = times[max(0, frame - window) : frame + window + 1]
    return statistics.median(chosen)


def plot(found: dict[str, list[tuple[float, int]]], path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, (ax_t, ax_c) = plt.subplots(1, 2, figsize=(11, 4))
    for name, steps in found.items():
        ax_t.plot(range(len(steps)), [1e3 * s for s, _ in steps], label=name, lw=1)
        ax_c.plot(range(len(steps)), [b / 1e6 for _, b in steps], label=name)
    ax_t.set(title="time of a step", xlabel="frame index", ylabel="ms")
    ax_c.set(title="trunk cache after the step", xlabel="frame index", ylabel="MB")
    ax_t.legend()
    ax_c.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=1000, help="frames streamed")
    p.add_argument("--at", type=int, nargs="+", default=[20, 200, 1000], help="frame indices (1-based) to report")
    p.add_argument("--window", type=int, default=5, help="each reported time: the median of this many steps either side")
    p.add_argument("--size", type=int, default=112, help="square image side (multiple of 14)")
    p.add_argument("--width", type=int, default=32)
    p.add_argument("--heads", type=int, default=2)
    p.add_argument("--sigma", type=int, default=9)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--out", default="benchmarks/results")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    at = [min(a, args.frames) - 1 for a in args.at]
    found = run(args.frames, args.size, args.width, args.heads, args.sigma)
    rows = []
    for frame in at:
        row = {"frame": frame + 1}
        for name, steps in found.items():
            row[f"{name} ms"] = 1e3 * median_around([s for s, _ in steps], frame, args.window)
            row[f"{name} cache MB"] = steps[frame][1] / 1e6
        rows.append(row)
    print(f"StreamVGGT stand-in, width {args.width}, {args.heads} heads, {args.size}x{args.size}, AVGGT(sigma={args.sigma}) "
          f"with the preset's converted layers, {torch.get_num_threads()} threads, the two in turns a frame at a time")
    print(format_table(rows))
    first, last = rows[0], rows[-1]
    ratios = {name: last[f"{name} ms"] / first[f"{name} ms"] for name in found}
    print(f"step time at frame {last['frame']} over frame {first['frame']}: upstream {ratios['upstream']:.2f}x, "
          f"AVGGT {ratios['AVGGT']:.2f}x ({ratios['AVGGT'] / ratios['upstream']:.2f} of upstream's ratio); "
          f"cache a frame: upstream {(found['upstream'][-1][1] - found['upstream'][0][1]) / max(1, args.frames - 1) / 1e6:.3f} MB, "
          f"AVGGT {(found['AVGGT'][-1][1] - found['AVGGT'][0][1]) / max(1, args.frames - 1) / 1e6:.3f} MB")
    out = Path(args.out)
    every = [{"frame": t + 1, **{f"{name} ms": 1e3 * found[name][t][0] for name in found},
              **{f"{name} cache MB": found[name][t][1] / 1e6 for name in found}} for t in range(args.frames)]
    written = write_rows(every, out / "streaming")
    if plot(found, out / "streaming.png"):
        written.append(out / "streaming.png")
    print("wrote " + ", ".join(map(str, written)))


if __name__ == "__main__":
    main()
