"""``torch.distributed`` stood in for by a group of two processes that hold the same frames,
in one process and without NCCL, each collective first checking what NCCL would refuse:
a tensor that is not on the rank's compute device. Gloo takes CPU tensors, so a run on
gloo cannot show it; the tests (on CPU, with host memory marked) and the GPU check (on
CUDA, where host memory is the CPU) run frame-parallel under this instead.

    with MirrorWorld(torch.device("cuda")).installed():
        avggt.distributed.run(model, images, sharded=True)   # what rank 0 of two would do
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, Iterator

import torch
import torch.distributed as dist

# Every collective torch.distributed has that the frame-parallel code might call; the ones
# it calls are simulated, any other fails so that a new use gets its check.
COLLECTIVES = ("all_gather", "all_gather_into_tensor", "all_gather_object", "all_reduce", "all_to_all", "all_to_all_single",
               "broadcast", "broadcast_object_list", "gather", "gather_object", "reduce", "reduce_scatter",
               "reduce_scatter_tensor", "scatter", "send", "recv", "isend", "irecv", "barrier")


class MirrorWorld:
    """A group of ``world`` processes whose others hold what this one (rank 0) holds, as
    ``avggt.distributed.run(..., sharded=True)`` with every rank given the same frames:
    ``all_gather`` and ``gather`` copy this rank's tensor to every slot, a sum over ranks is
    ``world`` times it. Each collective first raises, as NCCL does, for a tensor that is
    not on ``device`` or that ``in_host_memory`` says is in host memory (the CPU tests mark
    host memory so, since there it is the compute device too)."""

    def __init__(self, device: torch.device, world: int = 2, in_host_memory: Callable[[torch.Tensor], bool] = lambda t: False) -> None:
        self.device, self.world, self.in_host_memory = torch.device(device), world, in_host_memory
        self.calls: list[str] = []  # the collectives made, in order

    def check(self, what: str, *tensors: torch.Tensor) -> None:
        self.calls.append(what)
        for t in tensors:
            if self.in_host_memory(t) or t.device != self.device:
                raise RuntimeError(f"{what} was handed a tensor of shape {tuple(t.shape)} in host memory ({t.device}), "
                                   f"not on the rank's device {self.device}: NCCL would refuse it")

    def all_gather(self, out: list[torch.Tensor], t: torch.Tensor, group: Any = None, async_op: bool = False) -> None:
        self.check("all_gather", t, *out)
        for o in out:
            o.copy_(t)

    def broadcast(self, t: torch.Tensor, src: int, group: Any = None, async_op: bool = False) -> None:
        self.check("broadcast", t)

    def gather(self, t: torch.Tensor, gather_list: list[torch.Tensor] | None = None, dst: int = 0, group: Any = None,
               async_op: bool = False) -> None:
        self.check("gather", t, *(gather_list or []))
        for o in gather_list or []:
            o.copy_(t)

    def all_reduce(self, t: torch.Tensor, op: Any = dist.ReduceOp.SUM, group: Any = None, async_op: bool = False) -> None:
        self.check("all_reduce", t)
        if op == dist.ReduceOp.SUM:
            t.mul_(self.world)

    @contextlib.contextmanager
    def installed(self) -> Iterator[MirrorWorld]:
        """``torch.distributed`` as this group while active (its collectives, rank, size)."""
        replaced = {name: getattr(self, name, _unsimulated(name)) for name in COLLECTIVES}
        replaced.update(is_available=lambda: True, is_initialized=lambda: True, get_rank=lambda group=None: 0,
                        get_world_size=lambda group=None: self.world, get_global_rank=lambda group, rank: rank)
        saved = {name: getattr(dist, name) for name in replaced}
        try:
            for name, fn in replaced.items():
                setattr(dist, name, fn)
            yield self
        finally:
            for name, fn in saved.items():
                setattr(dist, name, fn)


def _unsimulated(name: str) -> Callable[..., None]:
    def call(*args, **kwargs):
        raise AssertionError(f"torch.distributed.{name} is not simulated by MirrorWorld (nor checked); add it there")
    return call
