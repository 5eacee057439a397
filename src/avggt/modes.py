"""The memory modes' names, which of them are exact, and the check of a ``memory=`` value.

One name per mode, the same in :func:`avggt.patch_model` (``memory=``), the config files,
:func:`avggt.inference.predict` and the planner:

- ``"all"``: upstream's forward, every trunk output kept (exact);
- ``"heads"``: only the trunk outputs the heads read are kept (exact);
- ``"chunked"``: ``"heads"``, and every trunk block and per-frame module computed in pieces
  (exact: the same operations on the same rows);
- ``"offload"``: ``"chunked"``, with what the heads read kept in (pinned) host memory and
  streamed back a chunk of frames at a time (exact: copies only);
- ``"bf16"``: ``"chunked"``, with what the heads read stored in bfloat16 (lossy).

What each mode does is in :mod:`avggt.memory`; which a family takes, in its memory plan.
"""

from __future__ import annotations

from typing import Any

MEMORY_MODES: dict[str, bool] = {"all": True, "heads": True, "chunked": True, "offload": True, "bf16": False}
MODE_SUMMARIES = {  # one line a mode, for the command line's help
    "all": "upstream's forward, every output kept",
    "heads": "only the outputs the heads read kept",
    "chunked": "heads, every block computed in pieces",
    "offload": "chunked, head inputs in host memory",
    "bf16": "chunked, head inputs stored in bfloat16",
}
CHUNKED_MODES = ("chunked", "offload", "bf16")
STORING_MODES = ("offload", "bf16")  # what the heads read is kept elsewhere or narrower


def check_memory(value: Any) -> None:
    """Raise a clear error unless ``value`` is one of :data:`MEMORY_MODES`."""
    if value not in MEMORY_MODES:
        accepted = ", ".join(f"{k!r} ({'exact' if v else 'lossy'})" for k, v in MEMORY_MODES.items())
        raise ValueError(f"memory must be one of {accepted}; got {value!r}")
