"""A family's memory plan: which modes it takes and which of its modules get which piece."""

from __future__ import annotations

from typing import Any

from torch import nn

from ..modes import CHUNKED_MODES, check_memory


class MemoryPlan:
    """A family's facts for the memory modes: its trunk blocks, the modules that run per
    frame, and the heads that read stored trunk outputs. ``swaps`` lists the class swaps a
    mode needs (empty for ``"all"`` / ``"heads"``, which the family's adapter runs). A family
    without a plan of its own takes only ``"all"`` / ``"heads"``."""

    modes: tuple[str, ...] = ("all", "heads")
    why_not: str = "its trunk blocks and heads are not mapped for chunking yet"

    def __init__(self, adapter: Any) -> None:
        self.adapter = adapter

    def check(self, memory: str) -> None:
        check_memory(memory)
        if memory not in self.modes:
            raise ValueError(
                f"memory={memory!r} is not supported for family {self.adapter.family_of()!r} "
                f"({type(self.adapter.model).__name__}): {self.why_not}; supported: {', '.join(map(repr, self.modes))}"
            )

    def swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        self.check(memory)
        if memory not in CHUNKED_MODES:
            return []
        return self.chunked_swaps(memory)

    def chunked_swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        raise NotImplementedError

    def frames_from_host(self, memory: str) -> bool:
        """Whether under ``memory`` the model reads its input images a chunk of frames at a
        time, each moved to the device as it is read (:meth:`avggt.memory.storage.Store.to_device`)."""
        return False
