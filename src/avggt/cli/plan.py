"""``avggt plan``: FLOPs, peak memory, time and the largest frame count that fits, before a run
(no weights, no GPU); a causal family's stream is planned by :mod:`.plan_stream`."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any, Callable

from ..adapters.family import Family
from ..adapters.registry import DEFAULT_FAMILY, FAMILIES
from . import plan_stream
from .arguments import (DEFAULT_MEMORY, FAMILY_NAMES, add_command, check_output, check_t_early, memory_mode, memory_option,
                        quiet_option, t_early_option)
from .formatting import table

EXAMPLE = "avggt plan --model vggt --frames 300 800 2000 --sigmas 2 4 9 --gpu h100"
PLAN_QUIET_S = 2.0  # avggt plan shows progress lines once it has run this long
SIZE = (518, 392)  # the planned image size where --size is not given, rounded down to the family's patch


def add_to(sub: Any) -> None:
    from ..planning import EFFICIENCY, GPUS

    p = add_command(sub, "plan", "FLOPs, peak memory, time and the largest frame count that fits, before a run (no weights, no GPU)",
                    EXAMPLE)
    p.add_argument("--model", default=DEFAULT_FAMILY, choices=FAMILY_NAMES, help="model family")
    p.add_argument("--frames", type=int, nargs="+", default=[300, 800, 2000], help="frame counts")
    p.add_argument("--size", default=None,
                   help="image WIDTHxHEIGHT, multiples of the patch size (default: 518x392; VGGT-Omega, 16-pixel patches: 512x384)")
    p.add_argument("--sigmas", type=int, nargs="+", default=[2, 4, 9], help="AVGGT sigmas to plan beside the original")
    p.add_argument("--dtype", default="bf16", choices=["bf16", "fp16", "fp32"], help="autocast dtype")
    p.add_argument("--gpu", default="h100", choices=sorted(GPUS), help="the card; --tflops / --mem-gb override it")
    p.add_argument("--tflops", type=float, default=None, help="the card's dense peak TFLOPs in --dtype")
    p.add_argument("--mem-gb", type=float, default=None, help="the card's memory in GB")
    p.add_argument("--efficiency", type=float, default=EFFICIENCY, help="share of the peak a forward reaches")
    p.add_argument("--out", default=None, help="also write OUT.csv and OUT.md")
    memory_option(p, DEFAULT_MEMORY)
    t_early_option(p)
    quiet_option(p)
    p.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    """The arguments checked, then the family's plan: a stream's for a causal family, else the whole sequence's."""
    if args.out:
        check_output("--out", args.out, create=True)
    fam = FAMILIES[args.model]
    memory = memory_mode(args, fam)
    check_t_early(args.t_early, fam)
    args.size = args.size or f"{SIZE[0] // fam.patch * fam.patch}x{SIZE[1] // fam.patch * fam.patch}"
    planner = plan_stream.command if fam.stream_step is not None else whole_sequence
    return planner(args, fam, memory)


def progress_lines(quiet: bool) -> Callable[[str], None]:
    """A ``progress(line)`` for the planner, which calls it as each traced forward starts: the
    line on stderr once tracing has run :data:`PLAN_QUIET_S`, saying that this trace starts now
    and how long the one before took (a line printed at a trace's start and read as its end would
    seem one trace late); nothing with ``--quiet``."""
    started: list[float] = []  # when the first trace started, and when the last one did

    def progress(line: str) -> None:
        now = time.perf_counter()
        before = f"; the trace before took {now - started[1]:.1f} s," if started else ","
        started[:] = [started[0] if started else now, now]
        if now - started[0] > PLAN_QUIET_S and not quiet:
            print(f"avggt plan: {line} (starts now{before} {now - started[0]:.0f} s so far)", file=sys.stderr, flush=True)

    return progress


def whole_sequence(args: argparse.Namespace, fam: Family, memory: str) -> int:
    """The plan of a model that sees every frame at once: a row a setting and frame count, and
    the largest frame count each setting fits."""
    from ..bench import write_rows
    from ..planning import plan

    rows = plan(fam.name, args.frames, args.size, args.sigmas, args.dtype, args.gpu, args.tflops, args.mem_gb, args.efficiency,
                memory=memory, t_early=args.t_early, progress=progress_lines(args.quiet))
    first = rows[0]
    exact = "exact" if first["exact"] else "lossy"
    print(f"{fam.name} at {args.size}, {args.dtype} (weights fp32, autocast), memory mode {memory} ({exact}), "
          f"{first['gpu']}; model: {first['source']}")
    print("TFLOPs as torch's FlopCounterMode counts them; TMACs: multiply-adds (fvcore-style, what papers quote), half of it")
    print(table(rows, ["setting", "frames", "TFLOPs", "TMACs", "FLOP speedup", "memory GB", "seconds", "fits"]))
    largest = {r["setting"]: r["max frames"] for r in rows}
    print(table([{"setting": k, "largest frame count that fits": v} for k, v in largest.items()]))
    if args.out:
        print("wrote " + ", ".join(map(str, write_rows(rows, args.out))))
    return 0
