"""The prepared CUDA check (one H100 / H200, under 8 minutes; each section has a time
budget, and what would start past it is skipped and said so):

1. the kernel on CUDA in bf16, fp16 and fp32 against the float64 reference on the same device;
2. half precision at scale: fp16 and bf16, cast and under autocast, at 100k tokens with
   keys and values of channel means up to 1.5 and up to 8 (std 0.3), every backend, against float64
   (finite, within 4e-3 / 2e-2 of the largest output);
3. device placement without NCCL: a VGGT stand-in run frame-parallel on one GPU under every
   memory mode, the images in host memory where the model moves them itself, through
   :class:`avggt.testing.collectives.MirrorWorld`, whose collectives refuse what NCCL would;
4. ``"offload"``'s copies: the full-size VGGT trunk at 100 frames under ``"heads"`` and
   ``"offload"`` with and without its side stream (does the copy overlap?), outputs
   against ``"heads"``'s;
5. full-size VGGT and pi3 trunks (1024 wide, 16 heads; aggregator / decoder only) at
   518 x 392 in bf16 for 100 and 300 frames: original vs AVGGT(4) and AVGGT(9), with time,
   FLOPs, peak memory, measured and FLOP-predicted speedup; one table printed last.

    python benchmarks/gpu_check.py [--out DIR]    # on the GPU machine (DIR: JSON and Markdown)
    python benchmarks/gpu_check.py --smoke        # tiny sizes on CPU: checks the script itself
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import Method, build_trunk, trunk_call  # noqa: E402

import avggt  # noqa: E402
from avggt.bench import format_table, measure  # noqa: E402
from avggt.inference import DTYPES  # noqa: E402
from avggt.memory.storage import CudaStreams, HostStore, default_store, using_store  # noqa: E402
from avggt.modes import MEMORY_MODES  # noqa: E402
from avggt.patch import takes_host_images  # noqa: E402
from avggt.testing import build, random_images  # noqa: E402
from avggt.testing.collectives import MirrorWorld  # noqa: E402

TOLERANCE = {"bf16": 2e-2, "fp16": 4e-3, "fp32": 1e-4}
BUDGET = {"kernel": 30, "half precision": 90, "placement": 40, "offload": 90, "models": 200}  # seconds, on one H100


class Section:
    """A part of the check with a time budget: :meth:`more` says whether another item may
    start (one that would start past the budget is skipped and counted)."""

    def __init__(self, name: str, budget: float) -> None:
        self.name, self.budget, self.start, self.skipped = name, budget, time.perf_counter(), 0
        print(f"\n== {name} (budget {budget:.0f} s)", flush=True)  # inf: no budget

    def more(self) -> bool:
        if time.perf_counter() - self.start <= self.budget:
            return True
        self.skipped += 1
        return False

    def done(self) -> dict:
        seconds = time.perf_counter() - self.start
        print(f"== {self.name}: {seconds:.0f} s{f', {self.skipped} item(s) skipped past the budget' if self.skipped else ''}", flush=True)
        return {"section": self.name, "seconds": round(seconds, 1), "budget": self.budget, "skipped": self.skipped}


def kernel_check(device: str, frames: int, grid: tuple[int, int]) -> bool:
    layout = avggt.Layout(batch=2, frames=frames, grid=grid, specials=5)
    sel = avggt.select_tokens(layout, (2, 2), (0,), "grid", device)
    gen = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 4, layout.num_tokens, 64, generator=gen, dtype=torch.float64).to(device) for _ in range(3))
    ok = True
    for dtype in ("bf16", "fp16", "fp32"):
        low = [t.to(DTYPES[dtype]) for t in (q, k, v)]
        for mean_weight in ("single", "count"):
            want = avggt.subsampled_attention(*(t.double() for t in low), sel.kept, sel.dropped, mean_weight=mean_weight, backend="reference")
            for backend in avggt.available_backends(device, DTYPES[dtype]):
                got = avggt.subsampled_attention(*low, sel.kept, sel.dropped, mean_weight=mean_weight, backend=backend)
                err = (got.double() - want).abs().max().item()
                passed = err <= TOLERANCE[dtype] and bool(torch.isfinite(got).all())
                ok &= passed
                print(f"kernel {dtype:4s} {mean_weight:6s} {backend:10s} max |err| {err:.2e}  {'PASS' if passed else 'FAIL'}", flush=True)
    return ok


def half_precision_check(device: str, frames: int, grid: tuple[int, int], section: Section) -> bool:
    """fp16 / bf16 on keys and values whose channel means are drawn up to 1.5 and up to 8
    (std 0.3; queries of mean zero), 1 key in 16 kept, at ``frames`` frames of ``grid`` (100k tokens at 96 frames of 28 x 37), every
    backend, cast and under autocast, against the float64 reference on the same rounded
    inputs: finite, and within the dtype's tolerance of the largest output."""
    layout = avggt.Layout(batch=1, frames=frames, grid=grid, specials=5)
    sel = avggt.select_tokens(layout, (4, 4), (0,), "grid", device)
    gen = torch.Generator().manual_seed(1)
    shape = (1, 4, layout.num_tokens, 64)
    ok = True
    for mean in (1.5, 8.0):
        q = torch.randn(shape, generator=gen).to(device)
        k, v = ((mean * torch.rand(shape[-1], generator=gen) + 0.3 * torch.randn(shape, generator=gen)).to(device) for _ in range(2))
        for dtype in ("fp16", "bf16"):
            low = [t.to(DTYPES[dtype]) for t in (q, k, v)]
            want = torch.empty(shape, dtype=torch.float64, device=device)
            for rows, out in avggt.kernels.subsampled_attention_chunks(*(t.double() for t in low), sel.kept, sel.dropped,
                                                                       chunk=8192, backend="reference"):
                want[:, :, rows] = out
            scale = want.abs().max().item()
            for backend in avggt.available_backends(device, DTYPES[dtype]):
                for how in ("cast", "autocast"):
                    if not section.more():
                        continue
                    with torch.autocast(torch.device(device).type, DTYPES[dtype]) if how == "autocast" else contextlib.nullcontext():
                        got = avggt.kernels.subsampled_attention(*(low if how == "cast" else (q, k, v)), sel.kept, sel.dropped, backend=backend)
                    finite = bool(torch.isfinite(got).all())
                    err = (got.double() - want).abs().max().item() / scale if finite else float("inf")
                    passed = finite and err <= TOLERANCE[dtype]
                    ok &= passed
                    print(f"{layout.num_tokens} tokens, channel means <= {mean:3.1f}, {dtype} {how:8s} {backend:10s} "
                          f"max |err| / max |out| {err:.2e}  {'PASS' if passed else 'FAIL'}", flush=True)
            del want
    return ok


def placement_check(device: str, size: tuple[int, int], section: Section) -> bool:
    """A VGGT stand-in frame-parallel over a mirrored group of two on this device, under
    every memory mode, the images in host memory where the model moves them itself: every
    collective is handed tensors on the device (NCCL's rule), and outputs left in host
    memory come back there."""
    ok = True
    for memory in MEMORY_MODES:
        if not section.more():
            continue
        torch.manual_seed(0)
        model = avggt.patch_model(build("vggt").requires_grad_(False).to(device), memory=memory, sigma=4, chunk_frames=2)
        images = random_images(1, 3, *size)
        world = MirrorWorld(torch.device(device))
        try:
            with torch.no_grad(), world.installed():
                given = images if takes_host_images(model) else images.to(device)
                out = avggt.distributed.run(model, given, sharded=True)
            where = {k: str(v.device) for k, v in out.items() if torch.is_tensor(v)}
            passed, note = all(v.shape[1] == 6 for v in out.values() if torch.is_tensor(v)), f"outputs on {sorted(set(where.values()))}"
        except RuntimeError as err:
            passed, note = False, str(err)
        ok &= passed
        print(f"placement {memory:8s} {len(world.calls)} collectives  {'PASS' if passed else 'FAIL'}  {note}", flush=True)
    return ok


class CurrentStreamOnly(CudaStreams):
    """CUDA's streams with the side stream the current one: offload's copies without overlap."""

    def new(self, device: torch.device):
        return torch.cuda.current_stream(device)


def offload_rows(args, section: Section) -> list[dict]:
    """The VGGT trunk under "heads", then "offload" with its side stream and without (its
    copies on the compute stream), in turns: time, peak device memory, and the largest
    difference of the last kept output from "heads"'s."""
    height, width = args.size
    frames = args.frames[0]
    model = build_trunk("vggt", args.width, args.heads, DTYPES[args.dtype], args.device)
    call = trunk_call(model, "vggt", frames, height, width)
    side = HostStore() if args.device.startswith("cuda") else HostStore(accelerated=lambda t: False)
    same = HostStore(CurrentStreamOnly()) if args.device.startswith("cuda") else side
    rows, want = [], None
    for name, memory, store in (("heads", "heads", None), ("offload, side stream", "offload", side), ("offload, one stream", "offload", same)):
        if not section.more():
            continue
        avggt.patch_model(model, sigma=4, memory=memory)
        ctx = using_store(model, lambda m, s=store: s if m == "offload" else default_store(m)) if store else contextlib.nullcontext()
        with ctx:
            m = measure(call, args.repeats, args.device)
        out = m.output.float().cpu()
        want = out if want is None else want
        rows.append({"VGGT trunk, frames": frames, "memory": name, "seconds": m.seconds, "peak GiB": (m.peak_bytes or 0) / 2**30,
                     "max |diff| vs heads": (out - want).abs().max().item()})
        print(format_table([rows[-1]]).splitlines()[-1], flush=True)
        del m, out
    avggt.unpatch_model(model)
    return rows


def model_rows(args, section: Section) -> list[dict]:
    rows = []
    height, width = args.size
    for family in ("vggt", "pi3"):
        model = build_trunk(family, args.width, args.heads, DTYPES[args.dtype], args.device)
        for frames in args.frames:
            base = None
            for name in ("original", "sigma4", "sigma9"):
                if not section.more():
                    continue
                Method.parse(name).apply(model)
                if args.device.startswith("cuda"):
                    torch.cuda.empty_cache()
                m = measure(trunk_call(model, family, frames, height, width), args.repeats, args.device)
                base = base or m  # the original's (it runs first)
                rows.append({
                    "family": family, "frames": frames, "method": name, "seconds": m.seconds, "GFLOPs": m.flops / 1e9,
                    "speedup": base.seconds / m.seconds, "FLOP-predicted": base.flops / m.flops,
                    "peak GiB": (m.peak_bytes or 0) / 2**30,
                })
                print(format_table([rows[-1]]).splitlines()[-1], flush=True)
                del m
        avggt.unpatch_model(model)
        del model
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda")
    p.add_argument("--frames", type=int, nargs="+", default=[100, 300])
    p.add_argument("--size", type=int, nargs=2, default=[392, 518], metavar=("H", "W"))
    p.add_argument("--width", type=int, default=1024)
    p.add_argument("--heads", type=int, default=16)
    p.add_argument("--dtype", default="bf16", choices=sorted(DTYPES))
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--out", type=Path, help="write gpu_check.json and gpu_check.md there")
    p.add_argument("--smoke", action="store_true", help="CPU, 2-3 frames of 56x70, width 64: checks the script only")
    args = p.parse_args(argv)
    if args.smoke:
        args.device, args.frames, args.size, args.width, args.heads, args.dtype = "cpu", [2, 3], [56, 70], 64, 2, "fp32"
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("gpu_check: no CUDA device here; run it on the GPU machine, or pass --smoke", file=sys.stderr)
        return 2
    start = time.perf_counter()
    name = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
    print(f"torch {torch.__version__} on {name}", flush=True)
    checks, sections = {}, []
    budget = {k: float("inf") if args.smoke else v for k, v in BUDGET.items()}  # CPU smoke: every item, whatever it takes
    section = Section("kernel", budget["kernel"])
    checks["kernel"] = kernel_check(args.device, frames=2 if args.smoke else 8, grid=(4, 5) if args.smoke else (28, 37))
    sections.append(section.done())
    section = Section("half precision", budget["half precision"])
    checks["half precision"] = half_precision_check(args.device, frames=2 if args.smoke else 96, grid=(4, 5) if args.smoke else (28, 37),
                                                    section=section)
    sections.append(section.done())
    section = Section("placement", budget["placement"])
    checks["placement"] = placement_check(args.device, (28, 42), section)
    sections.append(section.done())
    section = Section("offload", budget["offload"])
    offload = offload_rows(args, section)
    sections.append(section.done())
    section = Section("models", budget["models"])
    rows = model_rows(args, section)
    sections.append(section.done())
    verdict = "; ".join(f"{k} check {'PASS' if v else 'FAIL'}" for k, v in checks.items())
    print(f"\n{args.width} wide, {args.heads} heads, {args.size[0]}x{args.size[1]}, {args.dtype} on {name}; "
          f"{verdict}; {time.perf_counter() - start:.0f} s in all")
    print(format_table(offload))
    print(format_table(rows))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        report = {"device": name, "torch": torch.__version__, "checks": checks, "sections": sections, "offload": offload, "models": rows}
        (args.out / "gpu_check.json").write_text(json.dumps(report, indent=1))
        (args.out / "gpu_check.md").write_text(f"{name}, torch {torch.__version__}: {verdict}\n\n"
                                               f"{format_table(offload)}\n\n{format_table(rows)}\n")
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
