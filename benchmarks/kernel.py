"""One global attention layer at many token counts: dense SDPA vs SGA ``sdpa`` vs ``reference``.

    python benchmarks/kernel.py                      # CPU defaults: 16 heads x 64, 16x16 grid, sigma 4
    python benchmarks/kernel.py --frames 64 --repeats 3
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))

import avggt  # noqa: E402
from avggt.bench import format_table, measure, write_rows  # noqa: E402
from avggt.inference import DTYPES  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    p.add_argument("--grid", type=int, nargs=2, default=[16, 16], metavar=("N_H", "N_W"))
    p.add_argument("--specials", type=int, default=5)
    p.add_argument("--heads", type=int, default=16)
    p.add_argument("--head-dim", type=int, default=64)
    p.add_argument("--sigma", type=int, default=4)
    p.add_argument("--keep-first-frame", action="store_true")
    p.add_argument("--dtype", default="fp32", choices=sorted(DTYPES))
    p.add_argument("--device", default="cpu")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-reference", action="store_true", help="skip the (slow) reference backend")
    p.add_argument("--out", default="benchmarks/results", help="folder for kernel.csv / kernel.md")
    args = p.parse_args(argv)

    dtype, rows = DTYPES[args.dtype], []
    strides = avggt.sigma_to_strides(args.sigma)
    for frames in args.frames:
        layout = avggt.Layout(batch=1, frames=frames, grid=tuple(args.grid), specials=args.specials)
        sel = avggt.select_tokens(layout, strides, (0,) if args.keep_first_frame else (), "grid", args.device)
        gen = torch.Generator().manual_seed(frames)
        q, k, v = (torch.randn(1, args.heads, layout.num_tokens, args.head_dim, generator=gen).to(args.device, dtype) for _ in range(3))
        calls = {"dense": lambda: F.scaled_dot_product_attention(q, k, v)}
        for backend in ("sdpa",) + (() if args.no_reference else ("reference",)):
            calls[f"sga-{backend}"] = lambda b=backend: avggt.subsampled_attention(q, k, v, sel.kept, sel.dropped, backend=b)
        results = {name: measure(fn, args.repeats, args.device) for name, fn in calls.items()}
        dense = results["dense"]
        row = {"frames": frames, "tokens": layout.num_tokens, "kept": sel.kept.numel(),
               "key ratio": layout.num_tokens / sel.kept.numel(), "dense s": dense.seconds}
        for name, m in results.items():
            if name != "dense":
                row[f"{name} s"] = m.seconds
                row[f"{name} speedup"] = dense.seconds / m.seconds
                row[f"{name} / key ratio"] = row[f"{name} speedup"] / row["key ratio"]
                row[f"{name} FLOP ratio"] = dense.flops / m.flops
        rows.append(row)
        print(format_table([row]), flush=True)

    written = write_rows(rows, Path(args.out) / "kernel")
    print(f"\n{args.heads} heads x {args.head_dim}, grid {args.grid[0]}x{args.grid[1]} + {args.specials} specials, "
          f"sigma {args.sigma}, {args.dtype} on {args.device}\n{format_table(rows)}\nwrote " + ", ".join(map(str, written)))


if __name__ == "__main__":
    main()
