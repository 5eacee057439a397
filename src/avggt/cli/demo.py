"""``avggt demo``: the original against AVGGT on a random-weight VGGT aggregator, no downloads."""

from __future__ import annotations

import argparse
import sys
from typing import Any

import torch

from .arguments import add_command, quiet_option
from .formatting import table

EXAMPLE = "avggt demo\n  avggt demo --frames 8 32 --sigmas 4 9"


def add_to(sub: Any) -> None:
    from ..demo import FRAMES, REPEATS, SIGMAS

    p = add_command(sub, "demo", "original vs AVGGT(4/9) on a random-weight VGGT aggregator (no downloads; about a minute on "
                    "2 CPU cores)", EXAMPLE)
    p.add_argument("--frames", type=int, nargs="+", default=list(FRAMES), help="frame counts")
    p.add_argument("--size", type=int, default=196, help="square image side in pixels, a multiple of 14")
    p.add_argument("--sigmas", type=int, nargs="+", default=list(SIGMAS), help="AVGGT sigmas to compare")
    p.add_argument("--full", action="store_true", help="VGGT's real width: 1024 channels, 16 heads")
    p.add_argument("--repeats", type=int, default=REPEATS, help="timed rounds, the methods in turns, after the FLOP-counting one")
    quiet_option(p)
    p.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from ..demo import COLUMNS, demo_summary, run_demo

    rows = run_demo(frames=args.frames, size=args.size, full=args.full, sigmas=args.sigmas, repeats=args.repeats,
                    progress=None if args.quiet else sys.stderr.isatty())
    width = "1024 wide, 16 heads" if args.full else "256 wide, 4 heads (--full for VGGT's 1024)"
    print(f"\nRandom-weight VGGT aggregator (24 frame + 24 global blocks, {width}), {args.size}x{args.size} images, "
          f"{torch.get_num_threads()} CPU threads; median of {args.repeats} timed rounds, the methods in turns")
    print(table(rows, COLUMNS))
    print(demo_summary(rows))
    return 0
