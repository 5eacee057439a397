"""A run as a COLMAP sparse model, the input of Gaussian-splatting and NeRF tools:
``OUT/images/`` (the images the model saw) and ``OUT/sparse/0/`` (cameras, world-to-camera
poses, confident coloured points), written with pycolmap (the ``colmap`` extra)."""

from __future__ import annotations

from pathlib import Path, PurePath
from types import ModuleType
from typing import Sequence

import numpy as np

from . import results

MAX_POINTS = 500_000
MODEL_PARTS = ("sparse", "images")  # what a model folder holds; an earlier model there is replaced whole


def require_pycolmap(purpose: str = "writing a COLMAP model") -> ModuleType:
    """The pycolmap module, or an ImportError naming ``purpose`` and the extra to install."""
    try:
        import pycolmap
    except ImportError:
        raise ImportError(f"{purpose} needs pycolmap: pip install 'avggt[colmap]'") from None
    return pycolmap


def write_colmap(
    result: results.Result,
    folder: str | Path,
    image_names: Sequence[str] | None = None,
    conf_quantile: float | results.Cut = results.CONF_QUANTILE,
    max_points: int = MAX_POINTS,
    seed: int = 0,
    text: bool = False,
) -> dict[str, int]:
    """Write ``result`` (the arrays of :func:`avggt.inference.predict` plus ``images``) as a
    COLMAP model in ``folder``; returns the counts written.

    - One PINHOLE camera per frame, at the model's input size: VGGT's intrinsics, or for pi3
      those fitted to its camera-frame points (:func:`avggt.results.intrinsics`). COLMAP puts
      the centre of pixel ``(0, 0)`` at ``(0.5, 0.5)``, the models at ``(0, 0)``: the
      principal point is shifted by half a pixel on the way.
    - Image poses are the predicted world-to-camera ``extrinsic`` (COLMAP's ``cam_from_world``).
    - Points: the confident world points (:func:`avggt.results.sample_points`), at most
      ``max_points`` (a seeded random subset), coloured by their pixel; each has a one-view
      track, observed at the centre of the pixel it was predicted for.
    - ``images/NAME`` holds the input images as the model saw them (resized and cropped), so
      the cameras fit them; ``image_names`` default to ``frame_0000.png``, ...; a given name
      is a path relative to ``images/`` (``sub/a.png`` makes ``images/sub``) and must stay
      inside it: an absolute name or a ``..`` part is refused before anything is written.

    Binary files by default, ``text=True`` for ``.txt``. The model is written into a
    temporary folder beside ``folder`` and renamed into place whole
    (:func:`avggt.results.atomic_output`): an interrupted write leaves an earlier model as it was.
    A ``folder`` that holds anything but ``sparse/`` and ``images/`` is refused.
    """
    pycolmap = require_pycolmap()
    results.require_cameras(result, "a COLMAP model")
    K = results.intrinsics(result)
    results.check_cameras(K)
    frames, height, width = results.shape_of(result, "conf")
    names = list(image_names) if image_names is not None else [f"frame_{i:04d}.png" for i in range(frames)]
    if len(names) != frames or len(set(names)) != frames:
        raise ValueError(f"image_names must be {frames} distinct names; got {len(names)} ({len(set(names))} distinct)")
    for name in names:
        _check_image_name(name)
    sample = results.sample_points(result, conf_quantile, max_points, seed)  # a frame at a time: a stream's store fits
    frame_of, row, col = sample.frame, sample.row, sample.col
    xyz, rgb = sample.points.astype(np.float64), (sample.rgb * 255).round().astype(np.uint8)

    folder = Path(folder)
    others = sorted(p.name for p in folder.iterdir() if p.name not in MODEL_PARTS) if folder.is_dir() else []
    if others:  # the model replaces the folder whole: refuse to take anything else with it
        raise ValueError(f"{folder} holds more than a COLMAP model ({', '.join(others[:5])}{', ...' if len(others) > 5 else ''}); "
                         "give a new folder or one that holds only sparse/ and images/")
    with results.atomic_output(folder, folder=True) as tmp:  # the earlier model stays until this one is whole
        _write_model(pycolmap, tmp, result, K, names, frame_of, row, col, xyz, rgb, text)
    return {"cameras": frames, "images": frames, "points": len(xyz)}


def _write_model(pycolmap: ModuleType, folder: Path, result: results.Result, K: np.ndarray, names: list[str],
                 frame_of: np.ndarray, row: np.ndarray, col: np.ndarray, xyz: np.ndarray, rgb: np.ndarray, text: bool) -> None:
    from PIL import Image

    frames, height, width = results.shape_of(result, "conf")
    sparse, image_dir = folder / "sparse" / "0", folder / "images"
    sparse.mkdir(parents=True, exist_ok=True)
    image_dir.mkdir(parents=True, exist_ok=True)
    model = pycolmap.Reconstruction()
    extrinsic = np.asarray(result["extrinsic"], dtype=np.float64)
    first_index = np.searchsorted(frame_of, np.arange(frames + 1))  # points are sorted by frame
    for i, frame in enumerate(results.frames(result, ("images",))):
        fx, fy, cx, cy = K[i, 0, 0], K[i, 1, 1], K[i, 0, 2] + 0.5, K[i, 1, 2] + 0.5
        model.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=width, height=height,
                                                          params=[fx, fy, cx, cy], camera_id=i + 1))
        mine = slice(first_index[i], first_index[i + 1])
        keypoints = np.stack([col[mine] + 0.5, row[mine] + 0.5], -1).astype(np.float64)
        image = pycolmap.Image(name=names[i], keypoints=keypoints, camera_id=i + 1, image_id=i + 1)
        model.add_image_with_trivial_frame(image, pycolmap.Rigid3d(extrinsic[i, :3, :4]))
        pixels = (frame["images"].transpose(1, 2, 0).clip(0, 1) * 255).round().astype(np.uint8)
        (image_dir / names[i]).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(pixels).save(image_dir / names[i])
    for p in range(len(xyz)):
        track = pycolmap.Track()
        track.add_element(int(frame_of[p]) + 1, int(p - first_index[frame_of[p]]))
        model.add_point3D(xyz[p], track, rgb[p])
    (model.write_text if text else model.write_binary)(str(sparse))


def _check_image_name(name: str) -> None:
    """Refuse an image name that would not stay inside ``images/``: COLMAP joins it there."""
    parts = PurePath(name).parts if isinstance(name, str) else ()
    if not parts or PurePath(name).anchor or ".." in parts:
        raise ValueError(
            f"image_names must be relative paths inside the model's images/ folder (such as 'a.png' or 'sub/a.png'), "
            f"without an absolute start or '..' parts; got {name!r}"
        )
