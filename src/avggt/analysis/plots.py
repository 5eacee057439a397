"""Pictures of the analysis (optional extra ``plot``: matplotlib), written as PNG files."""

from __future__ import annotations

from pathlib import Path

import torch

from ..results import save_figure
from .stats import LayerStats


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ImportError("plots need matplotlib: pip install 'avggt[plot]'") from None
    return plt


def plot_layer_curves(stats: list[LayerStats], path: str | Path, t_early: int | None = None, t_end: int | None = None) -> Path:
    """Shares, entropy, peak and distinct keys of each global layer across depth, with the
    suggested ``t_early`` / ``t_end`` marked."""
    plt = _pyplot()
    layers = [s.layer for s in stats]
    fig, (ax_share, ax_other) = plt.subplots(1, 2, figsize=(12, 4))
    for name in ("self_share", "same_position_share", "same_row_share", "other_share"):
        ax_share.plot(layers, [getattr(s, name) for s in stats], marker="o", label=name.replace("_share", ""))
    ax_share.set(title="top-k pairs by kind", xlabel="global layer", ylabel="share", ylim=(0, 1))
    ax_other.plot(layers, [s.entropy for s in stats], marker="o", label="mean row entropy")
    ax_other.plot(layers, [s.distinct_keys / max(1, len(s.topk.key)) for s in stats], marker="s", label="distinct keys / k")
    ax_other.plot(layers, [s.peak for s in stats], marker="^", label="peak")
    ax_other.set(title="concentration", xlabel="global layer")
    for ax in (ax_share, ax_other):
        for mark, label in ((t_early, "t_early"), (t_end, "t_end")):
            if mark is not None:
                ax.axvline(mark - 0.5 if label == "t_early" else mark + 0.5, color="k", ls="--", lw=1)
                ax.text(mark, ax.get_ylim()[1], label, ha="center", va="bottom", fontsize=8)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def plot_layer_attention(stats: LayerStats, images: torch.Tensor, path: str | Path, patch: int = 14, zoom: int = 64) -> Path:
    """One layer: the views side by side with arrows from each top-k query to its key (self
    pairs as circles), beside the attention matrix (when captured with ``full=True``) and a
    zoom on its top-left ``zoom x zoom`` corner."""
    plt = _pyplot()
    images = images[0] if images.ndim == 5 else images
    S, _, H, W = images.shape
    panels = 3 if stats.matrix is not None else 1
    fig, axes = plt.subplots(1, panels, figsize=(5 * S if panels == 1 else 6 + 4 * 2, 4), squeeze=False)
    ax = axes[0, 0]
    strip = torch.cat(list(images.float().clamp(0, 1).permute(0, 2, 3, 1)), dim=1)
    ax.imshow(strip.numpy())
    top = stats.topk

    def centre(frame, cell):
        return frame * W + (cell[1] + 0.5) * patch, (cell[0] + 0.5) * patch

    for qf, qc, kf, kc in zip(top.query_frame.tolist(), top.query_cell.tolist(), top.key_frame.tolist(), top.key_cell.tolist()):
        (x0, y0), (x1, y1) = centre(qf, qc), centre(kf, kc)
        if (qf, qc) == (kf, kc):
            ax.add_patch(plt.Circle((x0, y0), patch / 2, fill=False, color="yellow", lw=1.5))
        else:
            ax.annotate("", xy=(x1, y1), xytext=(x0, y0), arrowprops=dict(arrowstyle="->", color="red", lw=0.8))
    ax.set(title=f"global layer {stats.layer}: top-{len(top.key)} pairs", xticks=[], yticks=[])
    if stats.matrix is not None:
        axes[0, 1].imshow(stats.matrix.numpy(), cmap="viridis")
        axes[0, 1].set(title="attention (patch tokens)", xlabel="key", ylabel="query")
        axes[0, 2].imshow(stats.matrix[:zoom, :zoom].numpy(), cmap="viridis")
        axes[0, 2].set(title=f"zoom: first {zoom} tokens")
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def plot_sweep(rows: list[dict], param: str, path: str | Path) -> Path:
    """A sweep (:func:`avggt.analysis.sweep`): deviation from the unpatched model and speedup
    against the swept value."""
    plt = _pyplot()
    swept = [r for r in rows if r.get("config") != "original"]
    labels = [str(r[param]) for r in swept]
    deviations = [k for k in ("points_rel", "depth_rel", "ate", "rot_err") if k in swept[0]]
    fig, (ax_dev, ax_speed) = plt.subplots(1, 2, figsize=(11, 4))
    for key in deviations:
        ax_dev.plot(labels, [r[key] for r in swept], marker="o", label=key)
    ax_dev.set(title="deviation from the unpatched model", xlabel=param, yscale="log")
    ax_dev.legend(fontsize=8)
    ax_speed.plot(labels, [r["speedup"] for r in swept], marker="o", label="measured")
    ax_speed.plot(labels, [rows[0]["GFLOPs"] / r["GFLOPs"] for r in swept], ls="--", marker="s", label="FLOP-predicted")
    ax_speed.set(title="speedup", xlabel=param)
    ax_speed.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)
