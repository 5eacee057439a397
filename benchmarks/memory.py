"""Memory modes on CPU: measured peak memory against frame count, MB per frame, time cost.

For each family, setting and memory mode (:data:`avggt.modes.MEMORY_MODES`), a fresh
process (``python benchmarks/memory.py --worker ...``) runs one forward of the stand-in
model per frame count, in ascending order, and reports after each the peak bytes of tensors
alive at once (``avggt.bench.PeakMemory``: activations, inputs and outputs made in the
forward) and the process's peak RSS so far (``avggt.bench.peak_rss_bytes``; memory grows
with frames, so this is the peak at that count, allocator caching aside). The slope of
each against frames is the memory a frame costs; beside it the floor: the bytes a frame
must hold at the peak (its residual stream, what the heads read in the mode's dtype, its
input image and its outputs, fp32). The time of each mode is measured in one process, the
modes taking turns (``avggt.bench.measure_in_turns``), as a ratio to ``"all"`` with the
same setting; ``--time-only`` times ``"all"`` a second time in each round as a control, whose
ratio shows how much of a mode's difference this machine's noise could make.

    python benchmarks/memory.py                       # defaults below; table, CSV and PNG in benchmarks/results
    python benchmarks/memory.py --smoke               # tiny sizes, for the tests
    python benchmarks/memory.py --time-only --settings "AVGGT(4)" --families vggt pi3   # only the modes' times
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
import subprocess
import sys
from pathlib import Path

import torch

import avggt
from avggt.bench import PeakMemory, format_table, measure_in_turns, peak_rss_bytes, write_rows
from avggt.adapters.registry import detect, memory_plan
from avggt.modes import MEMORY_MODES
from avggt.testing import build, random_images

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import setting_panels  # noqa: E402

SETTINGS = {"original": dict(sigma=1, t_early=0), "AVGGT(4)": dict(sigma=4)}
FAMILIES = ("vggt", "pi3", "vggt_omega", "da3")


@dataclass(frozen=True)
class Frame:
    """A family's facts for the floor: special tokens and patch size (a frame's tokens), how
    many trunk outputs ``2C`` wide its heads read (with ``"all"``: how many it keeps), and
    its outputs' numbers a pixel."""

    specials: int
    patch: int
    read: int
    kept_in_all: int
    outputs: int


FRAMES = {
    "vggt": Frame(5, 14, 4, 24, 6),  # depth, its confidence, points, theirs
    "pi3": Frame(5, 14, 1, 1, 7),  # the last two layers side by side; points, local points, confidence
    "vggt_omega": Frame(17, 16, 4, 4, 6),  # upstream keeps only the 4 its heads read
    "da3": Frame(1, 14, 4, 4, 2),  # depth, confidence
}


def image_size(family: str, height: int, width_px: int) -> tuple[int, int]:
    """The images of ``family`` with the patch grid that ``height x width_px`` gives at patch 14."""
    p = FRAMES[family].patch
    return height // 14 * p, width_px // 14 * p


COLUMNS = ["family", "setting", "memory", "exact", "frames", "peak RSS MB", "peak tensors MB", "RSS MB / frame",
           "tensors MB / frame", "floor MB / frame", "slope / floor", "time vs all"]
TIME_COLUMNS = ["family", "setting", "memory", "exact", "time vs all"]


def _model(spec: dict) -> torch.nn.Module:
    torch.manual_seed(0)
    extra = dict(head_depth=2) if spec["family"] == "pi3" else {}
    model = build(spec["family"], embed_dim=spec["width"], num_heads=spec["heads"], **extra).requires_grad_(False)
    return avggt.patch_model(model, memory=spec["memory"], chunk_tokens=spec["chunk_tokens"], chunk_frames=spec["chunk_frames"],
                             **SETTINGS[spec["setting"]])


def worker(spec: dict) -> None:
    """One forward per frame count (ascending) in this fresh process; prints the peaks as JSON."""
    torch.set_num_threads(spec["threads"])
    model = _model(spec)
    found = []
    for frames in sorted(spec["frames"]):
        images = random_images(1, frames, *image_size(spec["family"], spec["height"], spec["width_px"]))
        with torch.no_grad(), PeakMemory() as meter:
            model(images)
        found.append({"frames": frames, "peak RSS MB": peak_rss_bytes() / 1e6, "peak tensors MB": meter.peak / 1e6})
        del images
    print(json.dumps(found))


def _run_worker(spec: dict) -> list[dict]:
    done = subprocess.run([sys.executable, __file__, "--worker", json.dumps(spec)], capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"worker {spec} failed:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def floor_bytes(family: str, memory: str, width: int, height: int, width_px: int) -> float:
    """Bytes one frame must hold at the peak: its image and what the heads read throughout,
    plus the residual stream during the trunk or the outputs during the heads (fp32)."""
    frame = FRAMES[family]
    H, W = image_size(family, height, width_px)
    tokens, pixels = frame.specials + (H // frame.patch) * (W // frame.patch), H * W
    read = frame.kept_in_all if memory == "all" else frame.read
    head_inputs = read * tokens * 2 * width * (2 if memory == "bf16" else 4)
    return 3 * pixels * 4 + head_inputs + max(tokens * width * 4, frame.outputs * pixels * 4)


def _slope(xs: list[int], ys: list[float]) -> float:
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)


CONTROL = "all (again)"


def time_ratios(args, family: str, setting: str) -> dict[str, float]:
    """Seconds of each mode over those of ``"all"``, the modes taking turns in this process
    (with :data:`CONTROL` last under ``--time-only``)."""
    torch.set_num_threads(args.threads)
    spec = dict(family=family, setting=setting, memory="all", width=args.width, heads=args.heads,
                chunk_tokens=args.chunk_tokens, chunk_frames=args.chunk_frames)
    model = _model(spec)
    images = random_images(1, args.time_frames, *image_size(family, args.height, args.width_px))
    settings = dict(chunk_tokens=args.chunk_tokens, chunk_frames=args.chunk_frames, **SETTINGS[setting])
    modes = ["all"] + [m for m in args.modes if m in modes_of(family) and m != "all"]  # the ratios' baseline
    setups = {m: (lambda m=m: avggt.patch_model(model, memory=m, **settings)) for m in modes}
    if args.time_only:
        setups[CONTROL] = setups["all"]
    found = measure_in_turns(setups, lambda: model(images), repeats=args.repeats)
    return {m: found[m].seconds / found["all"].seconds for m in setups}


def modes_of(family: str) -> tuple[str, ...]:
    """The memory modes ``family`` takes."""
    return memory_plan(detect(build(family))).modes


def measure(args) -> list[dict]:
    rows = []
    for family in args.families:
        for setting in args.settings:
            ratios = time_ratios(args, family, setting)
            if args.time_only:
                rows += [{"family": family, "setting": setting, "memory": memory, "exact": MEMORY_MODES.get(memory, True),
                          "time vs all": ratio} for memory, ratio in ratios.items()]
                print(format_table(rows[-len(ratios):], TIME_COLUMNS), flush=True)
                continue
            for memory in [m for m in args.modes if m in modes_of(family)]:
                spec = dict(family=family, setting=setting, memory=memory, frames=args.frames, width=args.width, heads=args.heads,
                            height=args.height, width_px=args.width_px, chunk_tokens=args.chunk_tokens,
                            chunk_frames=args.chunk_frames, threads=args.threads)
                found = _run_worker(spec)
                frames = [f["frames"] for f in found]
                rss = _slope(frames, [f["peak RSS MB"] for f in found])
                tensors = _slope(frames, [f["peak tensors MB"] for f in found])
                floor = floor_bytes(family, memory, args.width, args.height, args.width_px) / 1e6
                for f in found:
                    rows.append({"family": family, "setting": setting, "memory": memory, "exact": MEMORY_MODES[memory], **f,
                                 "RSS MB / frame": rss, "tensors MB / frame": tensors, "floor MB / frame": floor,
                                 "slope / floor": tensors / floor, "time vs all": ratios[memory]})
                print(format_table(rows[-len(found):], COLUMNS), flush=True)
    return rows


def plot(rows: list[dict], path: Path) -> bool:
    figure = setting_panels(rows)
    if figure is None:
        return False
    plt, fig, panels = figure
    for ax, (family, setting) in panels:
        for memory in dict.fromkeys(r["memory"] for r in rows):
            sel = [r for r in rows if (r["family"], r["setting"], r["memory"]) == (family, setting, memory)]
            if not sel:  # a mode this family does not take
                continue
            ax.plot([r["frames"] for r in sel], [r["peak tensors MB"] for r in sel], marker="o",
                    label=f"{memory} ({sel[0]['tensors MB / frame']:.2f} MB/frame)")
        ax.set(title=f"{family} {setting}", xlabel="frames", ylabel="peak activations MB (CPU, measured)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    p.add_argument("--modes", nargs="+", default=list(MEMORY_MODES), choices=list(MEMORY_MODES))
    p.add_argument("--frames", type=int, nargs="+", default=[8, 16, 32])
    p.add_argument("--time-frames", type=int, default=16, help="frames of the timed forwards (default 16)")
    p.add_argument("--height", type=int, default=56)
    p.add_argument("--width-px", type=int, default=84)
    p.add_argument("--width", type=int, default=256, help="model width (default 256)")
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--chunk-tokens", type=int, default=8192)
    p.add_argument("--chunk-frames", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--time-only", action="store_true", help="only the modes' times, no memory runs (no CSV or plot)")
    p.add_argument("--smoke", action="store_true", help="tiny sizes: VGGT, the original maths, 'all' and 'chunked', two frame counts, one repeat, one thread")
    p.add_argument("--out", default="benchmarks/results")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return worker(json.loads(args.worker))
    if args.smoke:
        args.frames, args.time_frames, args.height, args.width_px, args.width, args.heads, args.repeats = [2, 3], 2, 28, 42, 32, 2, 1
        args.threads = 1
        args.chunk_tokens, args.chunk_frames = 16, 2
        args.families, args.settings, args.modes = ["vggt"], ["original"], ["all", "chunked"]
    rows = measure(args)
    if args.time_only:
        print(f"\n{args.time_frames} frames of {args.height}x{args.width_px}, width {args.width}, fp32, {args.threads} thread(s), "
              f"chunks of {args.chunk_tokens} tokens / {args.chunk_frames} frames, {args.repeats} rounds\n{format_table(rows, TIME_COLUMNS)}")
        return
    out = Path(args.out)
    written = write_rows(rows, out / "memory", COLUMNS)
    if plot(rows, out / "memory.png"):
        written.append(out / "memory.png")
    print(f"\n{args.height}x{args.width_px} images, width {args.width}, fp32, {args.threads} thread(s), chunks of "
          f"{args.chunk_tokens} tokens / {args.chunk_frames} frames\n{format_table(rows, COLUMNS)}")
    print("wrote " + ", ".join(map(str, written)))


if __name__ == "__main__":
    sys.exit(main())
