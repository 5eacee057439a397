"""A long stream from the command line, as a user runs it: ``python -m avggt run --stream`` on a
folder of generated images, a child process whose resident memory (``/proc/PID/status``
VmRSS) is read as each of its status lines (``frame N (name): ..., cache X MB``) arrives.

Two runs of the same stream:

1. to the end: RSS at the frames ``--at``, beside the session's cache from the same line (on
   CPU the "device" cache is host memory, so RSS minus the cache is what the outputs and
   everything else hold), and the store complete at the end (every frame, every name);
2. killed with SIGKILL when the line of frame ``--kill-at`` arrives: the store left behind is
   opened (``avggt.framestore.load_result``: its frame count and names) and ``python -m avggt
   view STORE --glb`` must write the scene from it (exit 0).

The model is ``--weights random --model-class avggt.testing.streamvggt:StreamVGGT``: avggt's
StreamVGGT stand-in (width 32, 24 + 24 blocks), the same model ``--weights random`` builds
where upstream's package is not installed, and never upstream's 1B class, which it builds
where it is.

    python benchmarks/stream_cli.py                               # 1,000 frames of 56 x 42, killed at 500
    python benchmarks/stream_cli.py --frames 40 --at 1 20 40 --kill-at 20
"""

from __future__ import annotations

import argparse
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from stream_store import rss_mb  # noqa: E402

from avggt.bench import format_table  # noqa: E402
from avggt.framestore import load_result  # noqa: E402

STAND_IN = "avggt.testing.streamvggt:StreamVGGT"
STATUS = re.compile(r"frame (\d+) \((.+)\): .*cache ([\d.]+) MB")


def write_images(folder: Path, count: int, width: int, height: int, seed: int = 0) -> list[str]:
    """``count`` random PNGs of ``width x height`` in ``folder``; their names, in stream order."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    names = [f"{i:05d}.png" for i in range(count)]
    for name in names:
        Image.fromarray((rng.random((height, width, 3)) * 255).astype(np.uint8)).save(folder / name)
    return names


def stream(command: list[str], at: set[int], kill_at: int | None = None) -> tuple[list[dict], int, str]:
    """Run ``command`` (an ``avggt run --stream``), reading the child's RSS at each status line
    of a frame in ``at``; SIGKILL it at the line of frame ``kill_at``. The rows, the last frame
    whose line arrived, and the child's stdout (its summary)."""
    child = subprocess.Popen(command, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
    rows, last, start = [], 0, time.perf_counter()
    for line in child.stderr:
        match = STATUS.match(line)
        if match is None:
            continue
        last = int(match.group(1))
        if last in at or last == kill_at:
            rss, cache = rss_mb(child.pid), float(match.group(3))
            rows.append({"frame": f"{last:,}", "name": match.group(2), "RSS MB": f"{rss:.1f}", "cache MB": f"{cache:.1f}",
                         "RSS - cache MB": f"{rss - cache:.1f}", "seconds": f"{time.perf_counter() - start:.1f}"})
        if last == kill_at:
            child.send_signal(signal.SIGKILL)
            break
    child.wait()
    child.stderr.close()
    out = child.stdout.read()
    child.stdout.close()
    if kill_at is None and child.returncode != 0:
        raise SystemExit(f"the stream failed (exit {child.returncode}): {' '.join(command)}")
    if kill_at is not None and child.returncode != -signal.SIGKILL:
        raise SystemExit(f"the stream ended (exit {child.returncode}) before the line of frame {kill_at}")
    return rows, last, out


def check_store(store: Path, names: list[str], expected: int | None = None) -> str:
    """The store opened as ``avggt view`` opens it: its frames, their names, in words; an
    error unless its frames are the first inputs, in order (``expected`` of them where given)."""
    result = load_result(store)
    count = len(result["points"])
    if count != (count if expected is None else expected) or list(result["names"]) != names[:count]:
        raise SystemExit(f"{store}: {count} frames named {list(result['names'])[:3]}...; expected the first {expected} inputs")
    return f"{count} frames ({result['names'][0]} .. {result['names'][-1]}, the inputs in order), points {result['points'].shape}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--size", default="56x42", help="WIDTHxHEIGHT of the generated images (also --width)")
    parser.add_argument("--sigma", type=int, default=9)
    parser.add_argument("--at", type=int, nargs="+", default=[1, 100, 500, 1000], help="frames to report")
    parser.add_argument("--kill-at", type=int, default=500, help="the frame whose status line the second run is killed at")
    parser.add_argument("--dir", default=None, help="where the images and stores go (default: a temporary folder, removed after)")
    args = parser.parse_args()
    width, height = map(int, args.size.split("x"))
    folder = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="stream_cli_"))
    try:
        names = write_images(folder / "images", args.frames, width, height)
        common = [sys.executable, "-m", "avggt", "run", "--model", "streamvggt", "--weights", "random", "--model-class", STAND_IN,
                  "--stream", "--images", str(folder / "images"), "--width", str(width), "--sigma", str(args.sigma)]
        rows, _, summary = stream([*common, "--out", str(folder / "full.npz")], set(args.at))
        complete = check_store(folder / "full.zarr", names, args.frames)
        killed_rows, last, _ = stream([*common, "--out", str(folder / "killed.npz")], set(), kill_at=args.kill_at)
        kept = check_store(folder / "killed.zarr", names)
        view = subprocess.run([sys.executable, "-m", "avggt", "view", str(folder / "killed.zarr"), "--glb", str(folder / "killed.glb")],
                              capture_output=True, text=True)
    finally:
        if not args.dir:
            shutil.rmtree(folder, ignore_errors=True)
    print(f"python -m avggt run --model streamvggt --weights random --model-class {STAND_IN} --stream --width {width} "
          f"--sigma {args.sigma} on {args.frames} images of {width}x{height}:")
    print(format_table(rows, ["frame", "RSS MB", "cache MB", "RSS - cache MB", "seconds"]))
    print(f"store complete: {complete}")
    print(next((line for line in summary.splitlines() if line.startswith("load ")), summary.strip()))
    print(f"killed with SIGKILL at the line of frame {last} (RSS {killed_rows[-1]['RSS MB']} MB): the store holds {kept}")
    print(f"avggt view {folder.name}/killed.zarr --glb: exit {view.returncode}: {view.stdout.strip() or view.stderr.strip()}")
    if view.returncode != 0:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
