"""What ``avggt run`` writes (one scene's outputs as numpy arrays) and the views of it that the
PLY, COLMAP, preview and viewer outputs share: confident points, colours, cameras."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from .geometry import intrinsics_from_local_points

CONF_QUANTILE = 0.5  # keep the points whose confidence is at least its median
REQUIRED = ("points", "conf", "images", "extrinsic", "camera_to_world")

Result = Mapping[str, np.ndarray]


def load_result(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of an ``avggt run`` output ``.npz``, checked for the keys the views need."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"result file {str(path)!r} does not exist")
    try:
        with np.load(path) as data:
            result = {k: data[k] for k in data.files}
    except Exception as err:  # noqa: BLE001 - numpy raises several kinds for a bad file
        raise ValueError(f"{path} is not a readable .npz: {err}") from None
    missing = [k for k in REQUIRED if k not in result]
    if missing:
        raise ValueError(f"{path} lacks {', '.join(missing)}: write it with 'avggt run'")
    if "intrinsic" not in result and "local_points" not in result:
        raise ValueError(f"{path} has neither 'intrinsic' (VGGT) nor 'local_points' (pi3) to place the cameras")
    return result


def confident(result: Result, quantile: float = CONF_QUANTILE) -> np.ndarray:
    """Bool ``[S, H, W]``: finite points whose confidence is at least the ``quantile`` of all."""
    if not 0 <= quantile <= 1:
        raise ValueError(f"quantile must be in [0, 1]; got {quantile}")
    conf, finite = _finite(result)
    if not finite.any():
        return finite
    return finite & (conf >= np.quantile(conf[finite], quantile))


def _finite(result: Result) -> tuple[np.ndarray, np.ndarray]:
    """The confidence ``[S, H, W]`` and where it and the point are finite."""
    conf = np.asarray(result["conf"])
    return conf, np.isfinite(result["points"]).all(-1) & np.isfinite(conf)


def kept_points(result: Result, keep: np.ndarray) -> str:
    """What :func:`confident` kept of ``result``, in words: ``keep``'s count and the rule that
    chose it (every finite point where the confidence is one value everywhere)."""
    conf, finite = _finite(result)
    if finite.any() and np.ptp(conf[finite]) == 0:
        return f"{int(keep.sum()):,} points: all the finite ones, the confidence being one value everywhere"
    return f"{int(keep.sum()):,} of {int(finite.sum()):,} points, confidence at least its median"


def colors(result: Result) -> np.ndarray:
    """``[S, H, W, 3]`` colours in [0, 1] of every point: its pixel in the input image."""
    return np.clip(np.asarray(result["images"], dtype=np.float32).transpose(0, 2, 3, 1), 0, 1)


def intrinsics(result: Result) -> np.ndarray:
    """``[S, 3, 3]`` pixel intrinsics (VGGT's convention: pixel ``(v, u)`` at ``(u, v)``): the
    model's own (VGGT), or fitted to the camera-frame points for pi3, which predicts none
    (:func:`avggt.geometry.intrinsics_from_local_points` over the confident pixels)."""
    if "intrinsic" in result:
        return np.asarray(result["intrinsic"], dtype=np.float64)
    fitted = intrinsics_from_local_points(torch.from_numpy(np.asarray(result["local_points"])), torch.from_numpy(confident(result)))
    return fitted.numpy()


def require_cameras(result: Result, purpose: str) -> None:
    """Refuse, naming what is missing, a ``result`` without the cameras ``purpose`` needs: the
    poses (``extrinsic``) and intrinsics (``intrinsic``, or ``local_points`` to fit them from);
    a model that predicts world points only (MapAnything's stand-in) has neither."""
    missing = ["'extrinsic'"] if "extrinsic" not in result else []
    if "intrinsic" not in result and "local_points" not in result:
        missing.append("'intrinsic' (or 'local_points' to fit it from)")
    if missing:
        raise ValueError(f"{purpose} needs cameras, and this model's outputs have no {' nor '.join(missing)}: they hold "
                         f"{', '.join(sorted(k for k in result if k not in ('images', 'names', 'settings')))}")


def check_cameras(K: np.ndarray) -> None:
    """Refuse cameras no viewer or COLMAP tool can use: non-finite or non-positive focal lengths."""
    focal = np.stack([K[:, 0, 0], K[:, 1, 1]], -1)
    bad = ~(np.isfinite(focal).all(-1) & (focal > 0).all(-1))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{int(bad.sum())} of {len(K)} frames have unusable focal lengths (frame {i}: fx={focal[i, 0]:.4g}, "
                         f"fy={focal[i, 1]:.4g}); cameras need finite positive focals (random weights give such cameras)")


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray) -> None:
    """A binary little-endian PLY of ``points [N, 3]`` with ``colors [N, 3]`` in [0, 1].

    The format is a short header and one packed record per point, so no PLY library is needed.
    """
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    colors = (np.clip(np.asarray(colors, dtype=np.float32).reshape(-1, 3), 0, 1) * 255).round().astype(np.uint8)
    record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    data = np.empty(len(points), dtype=record)
    for i, axis in enumerate("xyz"):
        data[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        data[channel] = colors[:, i]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(data.tobytes())


def to_numpy(outputs: dict[str, Any]) -> dict[str, np.ndarray]:
    return {k: v.detach().float().cpu().numpy() for k, v in outputs.items() if torch.is_tensor(v)}
