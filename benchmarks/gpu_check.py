"""The prepared CUDA check (one H100 / H200, under 8 minutes):

1. the kernel on CUDA in bf16, fp16 and fp32 against the float64 reference on the same device;
2. full-size VGGT and pi3 trunks (1024 wide, 16 heads; aggregator / decoder only) at
   518 x 392 in bf16 for 100 and 300 frames: original vs AVGGT(4) and AVGGT(9), with time,
   FLOPs, peak memory, measured and FLOP-predicted speedup; one table printed last.

    python benchmarks/gpu_check.py                # on the GPU machine
    python benchmarks/gpu_check.py --smoke        # tiny sizes on CPU: checks the script itself
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import Method, build_trunk, trunk_call  # noqa: E402

import avggt  # noqa: E402
from avggt.bench import format_table, measure  # noqa: E402
from avggt.inference import DTYPES  # noqa: E402

TOLERANCE = {"bf16": 2e-2, "fp16": 4e-3, "fp32": 1e-4}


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


def model_rows(args) -> list[dict]:
    rows = []
    height, width = args.size
    for family in ("vggt", "pi3"):
        model = build_trunk(family, args.width, args.heads, DTYPES[args.dtype], args.device)
        for frames in args.frames:
            base = None
            for name in ("original", "sigma4", "sigma9"):
                Method.parse(name).apply(model)
                if args.device.startswith("cuda"):
                    torch.cuda.empty_cache()
                m = measure(trunk_call(model, family, frames, height, width), args.repeats, args.device)
                base = base or m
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
    ok = kernel_check(args.device, frames=2 if args.smoke else 8, grid=(4, 5) if args.smoke else (28, 37))
    rows = model_rows(args)
    print(f"\n{args.width} wide, {args.heads} heads, {args.size[0]}x{args.size[1]}, {args.dtype} on {name}; "
          f"kernel check {'PASS' if ok else 'FAIL'}; {time.perf_counter() - start:.0f} s in all")
    print(format_table(rows))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
