"""Frame-parallel scaling: measured on CPU processes, and modelled for GPUs.

1. Measured: the stand-in VGGT and pi3 at AVGGT(sigma), one process vs ``--ranks`` gloo
   processes (each with ``--threads`` CPU threads, so both runs use the same cores): time
   per forward, the bytes each rank received at each SGA layer (counted at the
   collectives) beside the bytes the layer needs (the kept keys and values of the other
   ranks, plus the small dropped-sum exchange), and each process's peak activation memory
   (tracked storage bytes, ``avggt.bench.PeakMemory``: of the forward with each rank
   keeping its own frames' outputs, and of one with the outputs joined on rank 0) and peak
   RSS. Every run, the single process too, is a fresh process.
2. Modelled: per-rank time and memory of VGGT-1B and pi3 at 518 x 392 for several frame
   counts and GPU counts, from the planned FLOPs and memory (``avggt.plan``'s fake-tensor
   forward) and the collective sizes: compute FLOPs / ranks at a share of the card's peak,
   plus, per global layer, the gathered keys / values over the interconnect (no overlap
   with compute assumed).

    python benchmarks/scaling.py                        # both parts, defaults below
    python benchmarks/scaling.py --skip-model --frames 8 --width 64
    python benchmarks/scaling.py --skip-measure --interconnect pcie
"""

from __future__ import annotations

import argparse
import datetime
import json
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.multiprocessing as mp

import avggt
from avggt.bench import PeakMemory, format_table, peak_rss_bytes, write_rows
from avggt.testing import build, random_images

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import setting_panels  # noqa: E402

INTERCONNECT_GBPS = {"nvlink": 450.0, "pcie": 50.0}  # per GPU and direction: H100 NVLink 4, PCIe 5 x16 in practice
LATENCY_S = 30e-6  # per collective
MEASURE_COLUMNS = ["family", "ranks", "rank", "frames", "seconds", "speedup", "SGA layer MB received", "needed MB",
                   "received / needed", "peak activations MB", "activations vs 1 process", "with outputs on rank 0 MB", "peak RSS MB"]
MODEL_COLUMNS = ["family", "setting", "frames", "GPUs", "compute s", "comm s", "total s", "speedup", "memory GB / GPU", "fits"]


def _model(spec: dict) -> torch.nn.Module:
    torch.manual_seed(0)
    model = build(spec["family"], embed_dim=spec["width"], num_heads=spec["heads"]).requires_grad_(False)
    return avggt.patch_model(model, sigma=spec["sigma"])


def _forward(spec: dict, run) -> dict:
    """Warm up, then time ``repeats`` forwards; the peak activations of one, the process's peak RSS."""
    images = random_images(1, spec["frames"], spec["size"], spec["size"])
    with torch.no_grad():
        run(images)
        with PeakMemory() as memory:
            run(images)
        times = []
        for _ in range(spec["repeats"]):
            start = time.perf_counter()
            run(images)
            times.append(time.perf_counter() - start)
    return {"seconds": statistics.median(times), "peak activations MB": memory.peak / 1e6, "peak RSS MB": peak_rss_bytes() / 1e6}


def measure_worker(rank: int, spec: dict, out: str) -> None:
    """One process of a group of ``spec["ranks"]`` (one process alone: the ordinary path)."""
    torch.set_num_threads(spec["threads"])
    torch.distributed.init_process_group("gloo", init_method=spec["init"], rank=rank, world_size=spec["ranks"],
                                         timeout=datetime.timedelta(seconds=600))
    try:
        model = _model(spec)
        stats = avggt.distributed.CommStats()
        found = _forward(spec, lambda x: avggt.distributed.run(model, x, stats=stats, gather="none"))
        with torch.no_grad(), PeakMemory() as joined:  # the same forward, the outputs joined on rank 0
            avggt.distributed.run(model, random_images(1, spec["frames"], spec["size"], spec["size"]))
        found["with outputs on rank 0 MB"] = joined.peak / 1e6
        layers = [n for w, n in stats.received if w == "kept keys and values"]
        meta = [n for w, n in stats.received if w == "dropped sums and counts"]  # one of each per SGA layer
        if layers:
            found.update(received=(sum(layers) + sum(meta)) / len(layers), needed=_needed_bytes(model, spec, rank))
        Path(out, f"rank{rank}.json").write_text(json.dumps(found))
    finally:
        torch.distributed.destroy_process_group()


def _needed_bytes(model, spec: dict, rank: int) -> float:
    """What one SGA layer must bring to ``rank``: the other ranks' kept keys and values
    (float32, every head) and their dropped key / value sums and counts (float64)."""
    cfg = avggt.patch_config(model)
    sizes = avggt.distributed.shard_sizes(spec["frames"], spec["ranks"])
    grid = (spec["size"] // 14,) * 2
    kept = 0
    for r, n in enumerate(sizes):
        if r != rank:
            layout = avggt.Layout(1, n, grid, 5, frame_offset=sum(sizes[:r]))
            kept += avggt.select_tokens(layout, cfg.strides, (0,) if cfg.keep_first_frame else ()).kept.numel()
    return kept * 2 * spec["width"] * 4 + (spec["ranks"] - 1) * (2 + 2 * spec["width"]) * 8


def _spawn(spec: dict, out: Path) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("*"):
        old.unlink()
    spec = {**spec, "init": f"file://{out.resolve()}/init"}
    mp.start_processes(measure_worker, args=(spec, str(out)), nprocs=spec["ranks"], start_method="spawn")
    return [json.loads((out / f"rank{rank}.json").read_text()) for rank in range(spec["ranks"])]


def measure(args) -> list[dict]:
    rows = []
    for family in args.families:
        spec = dict(family=family, frames=args.frames, size=args.size, width=args.width, heads=args.heads,
                    sigma=args.sigma, repeats=args.repeats)
        (single,) = _spawn({**spec, "ranks": 1, "threads": args.threads * args.ranks}, Path(args.out) / f"scaling-{family}-1")
        found = _spawn({**spec, "ranks": args.ranks, "threads": args.threads}, Path(args.out) / f"scaling-{family}-{args.ranks}")
        rows.append({"family": family, "ranks": 1, "rank": 0, "frames": args.frames, "speedup": 1.0,
                     "activations vs 1 process": 1.0, **{k: single[k] for k in ("seconds", "peak activations MB", "peak RSS MB")}})
        for rank, f in enumerate(found):
            rows.append({
                "family": family, "ranks": args.ranks, "rank": rank, "frames": args.frames, "seconds": f["seconds"],
                "speedup": single["seconds"] / f["seconds"], "SGA layer MB received": f["received"] / 1e6,
                "needed MB": f["needed"] / 1e6, "received / needed": f["received"] / f["needed"],
                "peak activations MB": f["peak activations MB"], "peak RSS MB": f["peak RSS MB"],
                "with outputs on rank 0 MB": f["with outputs on rank 0 MB"],
                "activations vs 1 process": f["peak activations MB"] / single["peak activations MB"],
            })
    return rows


def model_rows(args) -> list[dict]:
    """Per-GPU time and memory of frame-parallel AVGGT on ``args.gpu`` cards."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    from avggt.planning import CUDA_OVERHEAD_GB, EFFICIENCY, GPUS, forward_cost, planned_model

    card = GPUS[args.gpu]
    tflops = card.tflops["bf16"] * 1e12 * EFFICIENCY
    bandwidth = INTERCONNECT_GBPS[args.interconnect] * 1e9
    width, height = 518, 392
    rows = []
    for family in ("vggt", "pi3"):
        fake = FakeTensorMode()
        model, _ = planned_model(family, fake)
        weights_gb = sum(t.numel() * t.element_size() for t in (*model.parameters(), *model.buffers())) / 1e9
        for setting, sigma in (("original", None), (f"AVGGT({args.model_sigma})", args.model_sigma)):
            if sigma is not None:
                avggt.patch_model(model, sigma=sigma, keep_intermediates="heads")
            cfg = avggt.patch_config(model)
            blocks = avggt.adapters.detect(model).global_blocks()
            per_frame = 0 if cfg is None else cfg.t_early + (0 if cfg.t_end is None else len(blocks) - 1 - cfg.t_end)
            global_layers = len(blocks) - per_frame  # the layers that gather keys and values
            dim = blocks[0].attn.qkv.in_features
            for frames in args.model_frames:
                flops, peak = forward_cost(model, fake, frames, width, height, "bf16")
                grid = (height // 14, width // 14)
                layout = avggt.Layout(1, frames, grid, 5)
                kept = layout.num_tokens if cfg is None else avggt.select_tokens(
                    layout, cfg.strides, (0,) if cfg.keep_first_frame else ()).kept.numel()
                base = None
                for gpus in args.gpus:
                    local = -(-frames // gpus)
                    activations = peak if local == frames else forward_cost(model, fake, local, width, height, "bf16", flops=False)[1]
                    gathered = kept * 2 * dim * 2  # the layer's keys and values of the whole sequence, bf16
                    comm = 0.0 if gpus == 1 else global_layers * (gathered * (gpus - 1) / gpus / bandwidth + 2 * LATENCY_S)
                    compute = flops / gpus / tflops
                    memory = weights_gb + CUDA_OVERHEAD_GB + (activations + (gathered if gpus > 1 else 0)) / 1e9
                    total = compute + comm
                    base = base or total
                    rows.append({"family": family, "setting": setting, "frames": frames, "GPUs": gpus, "compute s": compute,
                                 "comm s": comm, "total s": total, "speedup": base / total, "memory GB / GPU": memory,
                                 "fits": memory <= card.memory_gb})
            avggt.unpatch_model(model)
    return rows


def plot(rows: list[dict], path: Path) -> bool:
    figure = setting_panels(rows)
    if figure is None:
        return False
    plt, fig, panels = figure
    for ax, (family, setting) in panels:
        for frames in dict.fromkeys(r["frames"] for r in rows):
            sel = [r for r in rows if (r["family"], r["setting"], r["frames"]) == (family, setting, frames)]
            ax.plot([r["GPUs"] for r in sel], [r["total s"] for r in sel], marker="o", label=f"{frames} frames")
            ax.scatter([r["GPUs"] for r in sel if not r["fits"]], [r["total s"] for r in sel if not r["fits"]],
                       marker="x", color="red", zorder=3)
        ax.set(title=f"{family} {setting}", xlabel="GPUs", ylabel="seconds per forward (x: does not fit)", xscale="log", yscale="log")
        ax.set_xticks(sorted({r["GPUs"] for r in rows}), labels=[str(g) for g in sorted({r["GPUs"] for r in rows})])
        ax.minorticks_off()
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--families", nargs="+", default=["vggt", "pi3"], choices=["vggt", "pi3"])
    p.add_argument("--frames", type=int, default=16, help="measured: frames (default 16)")
    p.add_argument("--size", type=int, default=224, help="measured: square image side (default 224)")
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--sigma", type=int, default=4)
    p.add_argument("--ranks", type=int, default=2)
    p.add_argument("--threads", type=int, default=1, help="CPU threads per rank (the single process gets ranks x threads)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--model-frames", type=int, nargs="+", default=[300, 800, 2000, 5000])
    p.add_argument("--gpus", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--model-sigma", type=int, default=4)
    p.add_argument("--gpu", default="h100")
    p.add_argument("--interconnect", default="nvlink", choices=sorted(INTERCONNECT_GBPS))
    p.add_argument("--skip-measure", action="store_true")
    p.add_argument("--skip-model", action="store_true")
    p.add_argument("--out", default="benchmarks/results")
    args = p.parse_args(argv)
    out = Path(args.out)
    written = []
    if not args.skip_measure:
        rows = measure(args)
        written += write_rows(rows, out / "scaling_measured", MEASURE_COLUMNS)
        print(f"\nmeasured: {args.frames} frames of {args.size}x{args.size}, width {args.width}, AVGGT({args.sigma}), "
              f"fp32, {args.threads} thread(s) per rank\n{format_table(rows, MEASURE_COLUMNS)}", flush=True)
    if not args.skip_model:
        rows = model_rows(args)
        written += write_rows(rows, out / "scaling_model", MODEL_COLUMNS)
        if plot(rows, out / "scaling_model.png"):
            written.append(out / "scaling_model.png")
        print(f"\nmodelled: 518x392, bf16, {args.gpu} ({args.interconnect}, {INTERCONNECT_GBPS[args.interconnect]:.0f} GB/s "
              f"per direction), keep_intermediates='heads'\n{format_table(rows, MODEL_COLUMNS)}")
    print("wrote " + ", ".join(map(str, written)))


if __name__ == "__main__":
    sys.exit(main())
