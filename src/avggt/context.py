"""Per-thread state of a patched model's forward: the running call and the frame-parallel
shard. Thread-local rather than a ContextVar, which ``torch.compile`` cannot trace; set in
``__init__`` (run once per thread), so that a compiled graph's guards on it hold from the
first call on."""

from __future__ import annotations

import threading
from typing import Any


class _ThreadState(threading.local):
    def __init__(self) -> None:
        self.call: Any = None  # avggt.patch's record of the running forward
        self.shard: Any = None  # avggt.distributed's shard of the sequence, while it runs
        self.trunk_input: Any = None  # what a trimmed VGGT forward wants from the first block


STATE = _ThreadState()
