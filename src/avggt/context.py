"""Per-thread state of a patched model's forward: the running call and the frame-parallel
shard. Thread-local rather than a ContextVar, which ``torch.compile`` cannot trace; set in
``__init__`` (run once per thread), so that a compiled graph's guards on it hold from the
first call on.

Each entry belongs to the call that set it: whoever sets one saves the previous value and
restores it, and whoever reads one checks that it is its own (a patched model may run
inside another's forward, from a hook, on the same thread)."""

from __future__ import annotations

import threading
from typing import Any


class _ThreadState(threading.local):
    def __init__(self) -> None:
        self.call: Any = None  # avggt.patch's record of the running forward
        self.shard: Any = None  # avggt.distributed's Shard of the sequence, while it runs its model
        self.trunk_input: Any = None  # (the trimmed trunk's call, what it wants from its first block)
        self.block_output: Any = None  # (a trunk block, the tensor its caller wants its output written into)
        self.disposable: Any = None  # (a model, a tensor its forward made for its trunk, which the trunk may free)
        self.store: Any = None  # (a model, the store maker avggt.memory.storage.using_store installed for it)

    def shard_of(self, entry: Any) -> Any:
        """The frame-parallel shard if ``avggt.distributed.run`` is running the model whose
        entry module is ``entry``; ``None`` for any other model, patched or not."""
        shard = self.shard
        return shard if shard is not None and shard.entry is entry else None


STATE = _ThreadState()
