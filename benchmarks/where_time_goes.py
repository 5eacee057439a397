"""Where a trunk's time goes: per-op and per-module tables of the original and patched
trunks, profiled in turns in one process (random weights).

Per op: self CPU time of each ATen op under ``torch.profiler``, summed over the forward.
Per module: wall time inside each module (inclusive of its children), the module names
with their block indices folded (``global_blocks.*.attn``), timed with forward hooks in
rounds of their own (no profiler running). Each table shows each method's seconds and the
difference to the original's.

    python benchmarks/where_time_goes.py --families vggt --frames 16 --full
    python benchmarks/where_time_goes.py --upstream --families vggt pi3 --frames 16   # the upstream classes
    python benchmarks/where_time_goes.py --upstream --families pi3 --frames 16 --dtype bf16
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import METHOD_HELP, TRUNKS, Method, build_trunk, trunk_call  # noqa: E402

import avggt  # noqa: E402
from avggt.bench import format_table  # noqa: E402
from avggt.inference import DTYPES  # noqa: E402


def op_seconds(call) -> dict[str, float]:
    """Self CPU seconds of every op in one ``call()``."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        call()
    return {e.key: e.self_cpu_time_total / 1e6 for e in prof.key_averages()}


def module_seconds(model: torch.nn.Module, call) -> dict[str, float]:
    """Inclusive wall seconds inside each module of ``model`` in one ``call()``, by name with
    indices folded to ``*``."""
    found: dict[str, float] = defaultdict(float)
    started: dict[int, list[float]] = defaultdict(list)
    handles = []
    for name, module in model.named_modules():
        key = re.sub(r"\.\d+(?=\.|$)", ".*", name) or "(whole)"

        def pre(m, args):
            started[id(m)].append(time.perf_counter())

        def post(m, args, out, key=key):
            found[key] += time.perf_counter() - started[id(m)].pop()

        handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]
    try:
        call()
    finally:
        for h in handles:
            h.remove()
    return dict(found)


def table(per_method: dict[str, dict[str, float]], label: str, top: int) -> str:
    """The ``top`` rows by largest time in any method, each method's seconds and its
    difference to the first method's."""
    methods = list(per_method)
    base = per_method[methods[0]]
    keys = sorted(set().union(*per_method.values()), key=lambda k: -max(m.get(k, 0.0) for m in per_method.values()))
    rows = []
    for key in keys[:top]:
        row = {label: key}
        for m in methods:
            row[m] = per_method[m].get(key, 0.0)
            if m != methods[0]:
                row[f"{m} - {methods[0]}"] = row[m] - base.get(key, 0.0)
        rows.append(row)
    total = {label: "(all ops)" if label == "op" else "(sum of rows)"}
    for m in methods:
        total[m] = sum(per_method[m].values()) if label == "op" else sum(r[m] for r in rows)
        if m != methods[0]:
            total[f"{m} - {methods[0]}"] = total[m] - total[methods[0]]
    columns = [label] + [c for m in methods for c in ([m] if m == methods[0] else [m, f"{m} - {methods[0]}"])]
    return format_table(rows + [total], columns)


def median_dicts(runs: list[dict[str, float]]) -> dict[str, float]:
    return {k: statistics.median(r.get(k, 0.0) for r in runs) for k in set().union(*runs)}


@torch.no_grad()
def profile(family: str, args) -> None:
    model = build_trunk(family, args.width, args.heads, DTYPES[args.dtype], upstream=args.upstream)
    call = trunk_call(model, family, args.frames, args.size, args.size)
    methods = [Method.parse(m) for m in args.methods]
    ops, modules, seconds = ({m.name: [] for m in methods} for _ in range(3))
    for round_ in range(1 + args.repeats):
        for method in methods:
            method.apply(model)
            if round_ == 0:
                call()  # warm-up: caches, allocator
                continue
            ops[method.name].append(op_seconds(call))
            modules[method.name].append(module_seconds(model, call))
            start = time.perf_counter()
            call()
            seconds[method.name].append(time.perf_counter() - start)
    avggt.unpatch_model(model)
    what = "upstream" if args.upstream else f"stand-in, width {args.width}, {args.heads} heads"
    print(f"\n## {family} ({what}), {args.frames} frames of {args.size}x{args.size}, {args.dtype}, {torch.get_num_threads()} threads")
    print("plain forward seconds (median): " + ", ".join(f"{m} {statistics.median(s):.3f}" for m, s in seconds.items()))
    print(f"\nper op, self CPU seconds under the profiler (median of {args.repeats}):\n")
    print(table({m: median_dicts(r) for m, r in ops.items()}, "op", args.top))
    print(f"\nper module, inclusive wall seconds (median of {args.repeats}):\n")
    print(table({m: median_dicts(r) for m, r in modules.items()}, "module", args.top))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, epilog=METHOD_HELP)
    p.add_argument("--families", nargs="+", default=["vggt", "pi3"], choices=sorted(TRUNKS))
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--methods", nargs="+", default=["original", "sigma4"])
    p.add_argument("--size", type=int, default=224, help="square image side (multiple of 14)")
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--full", action="store_true", help="the real width: 1024 channels, 16 heads")
    p.add_argument("--dtype", default="fp32", choices=sorted(DTYPES))
    p.add_argument("--upstream", action="store_true", help="the families' upstream classes (installed or on PYTHONPATH), at their size")
    p.add_argument("--repeats", type=int, default=1, help="profiled rounds (each profiles every method once)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--top", type=int, default=25, help="rows a table")
    args = p.parse_args(argv)
    if args.full:
        args.width, args.heads = 1024, 16
    if args.threads:
        torch.set_num_threads(args.threads)
    for family in args.families:
        profile(family, args)


if __name__ == "__main__":
    main()
