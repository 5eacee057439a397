"""Which device a module computes on."""

from __future__ import annotations

import torch
from torch import nn


def model_device(model: nn.Module, default: torch.device | None = None) -> torch.device | None:
    """The device of ``model``'s first parameter (or buffer); ``default`` without either."""
    t = next(model.parameters(), None)
    if t is None:
        t = next(model.buffers(), None)
    return default if t is None else t.device
