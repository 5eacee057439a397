"""``avggt plan`` of a causal model: the cache a frame adds, and the frames a 24 and an 80 GB
card (and ``--mem-gb``) hold, upstream's stream against AVGGT's at each of ``--sigmas``
(``--frames``, ``--tflops`` and ``--efficiency``, of a whole-sequence plan, do not apply)."""

from __future__ import annotations

import argparse

from ..adapters.family import Family
from .formatting import table
from .progress import Feedback


def command(args: argparse.Namespace, fam: Family, memory: str) -> int:
    from ..bench import write_rows
    from ..planning.stream import CARDS_GB, plan_stream

    cards = tuple(sorted({*CARDS_GB, *([args.mem_gb] if args.mem_gb else [])}))
    feedback = Feedback(args.quiet, 1, "avggt plan")
    feedback.step(f"stepping {fam.name} on fake tensors: upstream's stream and {len(args.sigmas)} sigmas")
    rows, what = plan_stream(fam.name, args.sigmas, args.size, args.dtype, cards, memory, args.t_early)
    feedback.close()
    print(f"{fam.name} streaming at {args.size}, {args.dtype} (weights fp32, autocast), a frame a step, each step's "
          f"outputs moved to host memory; upstream: the unpatched model, AVGGT: memory mode {memory}; model: {what}")
    print(table(rows))
    if args.out:
        print("wrote " + ", ".join(map(str, write_rows(rows, args.out))))
    return 0
