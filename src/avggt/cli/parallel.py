"""``torch.distributed`` start-up for a run under torchrun: frames split over the processes."""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
from typing import Iterator

import torch


def world_size() -> int:
    """The processes torchrun started (1 without torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


@contextlib.contextmanager
def frame_parallel(args: argparse.Namespace) -> Iterator[bool]:
    """Under torchrun (``WORLD_SIZE`` > 1): join its process group (NCCL on CUDA, gloo on CPU)
    with ``--timeout``, so that a process that fails cannot leave the others waiting forever,
    give each process its own GPU (``args.device`` set to it), and leave the group at the end.
    Yields whether the run is split over processes."""
    if world_size() <= 1:
        yield False
        return
    import torch.distributed as dist

    cuda = args.device.startswith("cuda")
    if cuda:
        args.device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        torch.cuda.set_device(args.device)
    dist.init_process_group("nccl" if cuda else "gloo", timeout=datetime.timedelta(seconds=args.timeout))
    try:
        yield True
    finally:
        dist.destroy_process_group()


def is_lead(parallel: bool) -> bool:
    """Whether this process reports and writes: the only one, or rank 0 of a split run."""
    return not parallel or torch.distributed.get_rank() == 0
