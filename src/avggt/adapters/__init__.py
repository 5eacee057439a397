"""Model families: one folder a family (its adapter, memory plan, input / output conventions
and upstream facts, in :class:`~.family.Family`), the capabilities some families share
(:mod:`.parts`), and the registry that finds them (:mod:`.registry`)."""

from __future__ import annotations

from .base import FamilyAdapter
from .family import Family
from .registry import ADAPTERS, FAMILIES, SUPPORTED, detect, family, get_preset

__all__ = ["ADAPTERS", "FAMILIES", "Family", "FamilyAdapter", "SUPPORTED", "detect", "family", "get_preset"]
