"""avggt: training-free AVGGT acceleration of VGGT, pi3 and the models built the same way, patched in place.

>>> import avggt
>>> avggt.patch_model(model, sigma=4)   # doctest: +SKIP
"""

from . import analysis, datasets, distributed, metrics
from .adapters.registry import get_preset
from .config import AVGGTConfig, available_configs, sigma_to_strides
from .eval import compare
from .kernels import BackendUnavailable, available_backends, subsampled_attention
from .modes import MEMORY_MODES
from .patch import is_patched, patch_config, patch_model, unpatch_model
from .planning import plan
from .selection import Layout, Selection, register_selection, select_tokens
from .streaming import StreamSession, stream

__version__ = "0.1.0"

__all__ = [
    "AVGGTConfig",
    "BackendUnavailable",
    "MEMORY_MODES",
    "Layout",
    "Selection",
    "available_backends",
    "available_configs",
    "compare",
    "get_preset",
    "is_patched",
    "patch_config",
    "patch_model",
    "plan",
    "register_selection",
    "select_tokens",
    "sigma_to_strides",
    "stream",
    "StreamSession",
    "subsampled_attention",
    "unpatch_model",
    "analysis",
    "datasets",
    "distributed",
    "metrics",
]
