"""The analysis toolkit: what each global-attention layer does, and a schedule from data.

>>> stats = avggt.analysis.capture(model, images)             # doctest: +SKIP
>>> avggt.analysis.suggest_schedule(stats)["t_early"]          # doctest: +SKIP
"""

from .stats import MAX_FULL_TOKENS, LayerStats, TopK, attention_stats, capture, classify, patch_coordinates
from .plots import plot_layer_attention, plot_layer_curves, plot_sweep
from .schedule import RotationResult, alignment_score, rotate_back, rotation_test, stay_shares, suggest_schedule
from .sweep import parse_sweep, sweep

__all__ = [
    "MAX_FULL_TOKENS", "LayerStats", "RotationResult", "TopK", "alignment_score", "attention_stats", "capture", "classify",
    "parse_sweep", "patch_coordinates", "plot_layer_attention", "plot_layer_curves", "plot_sweep", "rotate_back",
    "rotation_test", "stay_shares", "suggest_schedule", "sweep",
]
