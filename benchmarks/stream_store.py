"""Host memory of a long stream's outputs written to the frame store as they come: the
process's resident memory (VmRSS) against the frame index while 1,000 frames are appended
(``avggt.framestore.FrameStore``), then while the single npz is assembled from the store.

The frames are stand-in-sized (``--size``, the arrays ``avggt run --stream`` writes, float32,
random so they do not compress); ``--model`` steps a narrow StreamVGGT stand-in with AVGGT
and appends its real outputs instead (its cache then grows by its own small share a frame).
A flat line means the outputs leave memory as they are written.

    python benchmarks/stream_store.py                         # 1,000 frames of 112 x 112
    python benchmarks/stream_store.py --model --frames 1000   # the stand-in's own outputs
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from avggt.bench import format_table
from avggt.framestore import FrameStore


def rss_mb(pid: int | str = "self") -> float:
    """The resident memory of process ``pid`` (this one by default), in MB, from /proc."""
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS in /proc/{pid}/status (Linux only)")


def random_frames(height: int, width: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    while True:
        yield {"extrinsic": rng.normal(size=(3, 4)).astype(np.float32), "camera_to_world": rng.normal(size=(4, 4)).astype(np.float32),
               "intrinsic": rng.normal(size=(3, 3)).astype(np.float32), "depth": rng.random((height, width, 1), np.float32),
               "depth_conf": rng.random((height, width), np.float32), "points": rng.normal(size=(height, width, 3)).astype(np.float32),
               "conf": rng.random((height, width), np.float32), "images": rng.random((3, height, width), np.float32)}


def model_frames(height: int, width: int, seed: int = 0):
    import torch

    import avggt
    from avggt.results import to_numpy
    from avggt.testing import build, random_images

    torch.manual_seed(seed)
    session = avggt.stream(build("streamvggt", embed_dim=32, num_heads=2), sigma=9)
    while True:
        image = random_images(1, 1, height, width)[0, 0]
        yield {**to_numpy(session.step(image)), "images": image.float().numpy()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--size", default="112x112", help="WIDTHxHEIGHT of a frame")
    parser.add_argument("--flush-every", type=int, default=1)
    parser.add_argument("--model", action="store_true", help="append a StreamVGGT stand-in's outputs (AVGGT(9)) instead of random arrays")
    parser.add_argument("--at", type=int, nargs="+", default=[1, 10, 100, 250, 500, 750, 1000], help="frames to report")
    parser.add_argument("--dir", default=None, help="where the store and npz go (default: a temporary folder, removed after)")
    args = parser.parse_args()
    width, height = map(int, args.size.split("x"))
    folder = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="stream_store_"))
    frames = (model_frames if args.model else random_frames)(height, width)
    rows = []
    try:
        store = FrameStore.create(folder / "run.zarr", settings="{}", flush_every=args.flush_every)
        start = time.perf_counter()
        for i in range(1, args.frames + 1):
            store.append(next(frames), name=f"frame_{i - 1:05d}.png")
            if i in args.at:
                rows.append({"frame": i, "RSS MB": f"{rss_mb():.1f}", "seconds": f"{time.perf_counter() - start:.1f}",
                             "store MB": f"{sum(p.stat().st_size for p in (folder / 'run.zarr').rglob('*') if p.is_file()) / 1e6:.1f}"})
        store.close()
        appended = time.perf_counter() - start
        start = time.perf_counter()
        FrameStore.open(folder / "run.zarr").write_npz(folder / "run.npz")
        rows.append({"frame": "npz assembled", "RSS MB": f"{rss_mb():.1f}", "seconds": f"{time.perf_counter() - start:.1f}",
                     "store MB": f"npz {(folder / 'run.npz').stat().st_size / 1e6:.1f}"})
    finally:
        if not args.dir:
            shutil.rmtree(folder, ignore_errors=True)
    what = "a StreamVGGT stand-in's outputs (width 32, AVGGT(9))" if args.model else "random float32 arrays"
    print(f"{args.frames} frames of {width}x{height} ({what}) appended to a frame store, flushed every {args.flush_every}: "
          f"{appended:.1f} s, {appended / args.frames * 1e3:.1f} ms a frame")
    print(format_table(rows, ["frame", "RSS MB", "seconds", "store MB"]))


if __name__ == "__main__":
    main()
