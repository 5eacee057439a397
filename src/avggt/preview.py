"""A picture of a run for people without a 3D viewer: the confident points and the camera path
from two sides, in one PNG (matplotlib, the ``plot`` extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import results

CAMERA_COLOR = "#00a000"  # the camera path; points take their pixels' colours
MAX_POINTS = 50_000


def _axes_view(xyz: np.ndarray) -> np.ndarray:
    """OpenCV world axes (x right, y down, z forward) -> plot axes (x, z, up = -y)."""
    return np.stack([xyz[..., 0], xyz[..., 2], -xyz[..., 1]], -1)


def save_preview(result: results.Result, path: str | Path, conf_quantile: float | results.Cut = results.CONF_QUANTILE,
                 max_points: int = MAX_POINTS, seed: int = 0) -> Path:
    """Write ``path`` (PNG): on the left a perspective view, on the right the view from above,
    of at most ``max_points`` confident points (a seeded random subset, in their pixels'
    colours) and of the camera centres joined in frame order, each with a short stroke along
    its viewing direction; the first camera is a larger dot. Axes: the first camera's (VGGT
    and pi3 put the world there), with up = -y. Limits cover the middle 98% of the points, so
    a few far-off points do not shrink the scene to a dot."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.ticker import MaxNLocator
    except ImportError:
        raise ImportError("the preview needs matplotlib: pip install 'avggt[plot]'") from None
    sample = results.sample_points(result, conf_quantile, max_points, seed)  # a frame at a time: a stream's store fits
    xyz, rgb = sample.points.astype(np.float64), sample.rgb
    frames = results.shape_of(result, "conf")[0]
    cameras = "camera_to_world" in result  # MapAnything's stand-in predicts no cameras
    c2w = np.asarray(result["camera_to_world"], dtype=np.float64) if cameras else np.zeros((0, 4, 4))
    centres, forward = _axes_view(c2w[:, :3, 3]), _axes_view(c2w[:, :3, 2])
    points = _axes_view(xyz)
    extent = np.concatenate([centres, np.percentile(points, [1, 99], axis=0) if len(points) else np.zeros((1, 3))])
    margin = 0.05 * np.maximum(extent.max(0) - extent.min(0), 1e-9)
    low, high = extent.min(0) - margin, extent.max(0) + margin
    stroke = 0.08 * float((high - low).max())
    size = float(np.clip(20_000 / max(len(points), 1), 0.5, 8))

    fig = plt.figure(figsize=(12, 6), dpi=100)
    ax3d = fig.add_subplot(1, 2, 1, projection="3d")
    top = fig.add_subplot(1, 2, 2)
    ax3d.scatter(*points.T, c=rgb, s=size, depthshade=False, linewidths=0)
    if cameras:
        ax3d.plot(*centres.T, color=CAMERA_COLOR, linewidth=2, marker="o", markersize=4)
        ax3d.quiver(*centres.T, *(forward * stroke).T, color=CAMERA_COLOR, linewidth=1.5)
        ax3d.scatter(*centres[:1].T, color=CAMERA_COLOR, s=80)
    ax3d.set(xlim=(low[0], high[0]), ylim=(low[1], high[1]), zlim=(low[2], high[2]), xlabel="x", ylabel="z", zlabel="-y")
    ax3d.set_box_aspect(np.maximum(high - low, 1e-9))
    order = np.argsort(points[:, 2])  # draw low points first, so the view from above shows the tops
    top.scatter(points[order, 0], points[order, 1], c=rgb[order], s=size, linewidths=0)
    if cameras:
        top.plot(centres[:, 0], centres[:, 1], color=CAMERA_COLOR, linewidth=2, marker="o", markersize=4)
        top.quiver(centres[:, 0], centres[:, 1], forward[:, 0], forward[:, 1], color=CAMERA_COLOR, angles="xy", width=0.004)
        top.scatter(centres[:1, 0], centres[:1, 1], color=CAMERA_COLOR, s=80)
    top.set(xlim=(low[0], high[0]), ylim=(low[1], high[1]), xlabel="x", ylabel="z", aspect="equal")
    top.set_title("from above", pad=10)
    for axis in (ax3d.xaxis, ax3d.yaxis, ax3d.zaxis, top.xaxis, top.yaxis):
        axis.set_major_locator(MaxNLocator(4))  # a few ticks, so their labels do not run into each other
    path_note = "camera path in green" if cameras else "no cameras in this model's outputs"
    fig.suptitle(f"{frames} frames, {sample.kept:,} confident points ({len(xyz):,} drawn); {path_note}")
    fig.tight_layout(rect=(0, 0.05, 1, 0.94))
    return results.save_figure(fig, path)  # the earlier preview stays until this one is whole
