"""Readers for the local benchmark folders the paper evaluates on: frames and ground truth.

Every reader returns :class:`Scene` objects with camera-to-world poses (OpenCV axes, as
the datasets store them or converted), per-frame intrinsics and depth files where the
format has them. Frame sampling (``stride``, ``max_frames``) is applied by the readers.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .geometry import quaternion_to_matrix
from .images import IMAGE_SUFFIXES, sample_frames

FORMATS = ("7scenes", "tum", "colmap", "images")
SEVEN_SCENES_INTRINSICS = (585.0, 585.0, 320.0, 240.0)  # fx, fy, cx, cy of the dataset's Kinect


@dataclass
class Scene:
    """One sequence: image files and whatever ground truth the format provides."""

    name: str
    images: list[Path]
    c2w: torch.Tensor | None = None  # [N, 4, 4] float64
    intrinsics: torch.Tensor | None = None  # [N, 3, 3] float64, pixels of the original images
    depths: list[Path] | None = None
    depth_scale: float = 1.0  # stored depth units per metre
    points: np.ndarray | None = field(default=None, repr=False)  # [M, 3] sparse points (COLMAP)

    def __len__(self) -> int:
        return len(self.images)


def _intrinsic(fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:
    return torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float64)


def _pose(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3], pose[:3, 3] = rotation, translation
    return pose


def read_7scenes(folder: Path, stride: int = 1, max_frames: int | None = None) -> list[Scene]:
    """7-Scenes: ``seq-XX/frame-XXXXXX.color.png`` with ``.pose.txt`` (4x4 camera-to-world)
    and ``.depth.png`` (millimetres, 65535 invalid). ``folder`` is one sequence or a scene
    holding several ``seq-*`` folders."""
    sequences = sorted(p for p in folder.glob("seq-*") if p.is_dir()) or [folder]
    scenes = []
    for seq in sequences:
        colors = sorted(seq.glob("frame-*.color.png"))
        if not colors:
            continue
        colors = [colors[i] for i in sample_frames(len(colors), stride, max_frames)]
        stems = [c.name[: -len(".color.png")] for c in colors]
        poses = torch.stack([torch.from_numpy(np.loadtxt(seq / f"{s}.pose.txt").reshape(4, 4)) for s in stems])
        depths = [seq / f"{s}.depth.png" for s in stems]
        scenes.append(Scene(
            name=f"{folder.name}/{seq.name}" if seq != folder else folder.name, images=colors, c2w=poses.double(),
            intrinsics=_intrinsic(*SEVEN_SCENES_INTRINSICS).expand(len(colors), 3, 3).clone(),
            depths=depths if all(d.exists() for d in depths) else None, depth_scale=1000.0,
        ))
    if not scenes:
        raise FileNotFoundError(f"no 7-Scenes frames (frame-XXXXXX.color.png) under {folder}")
    return scenes


def _read_timestamped(path: Path) -> list[list[str]]:
    rows = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            rows.append(line.split())
    return rows


def _associate(stamps: list[float], targets: list[float], max_diff: float) -> list[int | None]:
    """For each stamp, the index of the nearest target stamp within ``max_diff`` seconds."""
    order = sorted(range(len(targets)), key=targets.__getitem__)
    sorted_targets = [targets[i] for i in order]
    found: list[int | None] = []
    for t in stamps:
        k = bisect.bisect_left(sorted_targets, t)
        near = [c for c in (k - 1, k) if 0 <= c < len(sorted_targets)]
        best = min(near, key=lambda c: abs(sorted_targets[c] - t), default=None)
        found.append(order[best] if best is not None and abs(sorted_targets[best] - t) <= max_diff else None)
    return found


def read_tum(folder: Path, stride: int = 1, max_frames: int | None = None, max_diff: float = 0.02) -> list[Scene]:
    """TUM RGB-D: ``rgb.txt`` (timestamp, file), ``groundtruth.txt`` (timestamp tx ty tz qx
    qy qz qw, camera-to-world) and optionally ``depth.txt``; each colour frame takes the
    nearest ground-truth pose (and depth frame) within ``max_diff`` seconds, as TUM's
    ``associate.py`` does, and frames without a pose are skipped."""
    rgb = _read_timestamped(folder / "rgb.txt")
    truth = _read_timestamped(folder / "groundtruth.txt")
    stamps = [float(r[0]) for r in rgb]
    pose_index = _associate(stamps, [float(t[0]) for t in truth], max_diff)
    depth_rows = _read_timestamped(folder / "depth.txt") if (folder / "depth.txt").exists() else None
    depth_index = _associate(stamps, [float(d[0]) for d in depth_rows], max_diff) if depth_rows else None
    frames = [i for i, p in enumerate(pose_index) if p is not None and (depth_index is None or depth_index[i] is not None)]
    if not frames:
        raise FileNotFoundError(f"no colour frame of {folder / 'rgb.txt'} has a ground-truth pose within {max_diff} s")
    frames = [frames[i] for i in sample_frames(len(frames), stride, max_frames)]
    poses = []
    for i in frames:
        values = torch.tensor([float(v) for v in truth[pose_index[i]][1:8]], dtype=torch.float64)
        poses.append(_pose(quaternion_to_matrix(values[3:7]), values[:3]))
    depths = [folder / depth_rows[depth_index[i]][1] for i in frames] if depth_rows else None
    return [Scene(name=folder.name, images=[folder / rgb[i][1] for i in frames], c2w=torch.stack(poses),
                  depths=depths, depth_scale=5000.0)]


def _colmap_intrinsic(model: str, params: list[float]) -> torch.Tensor:
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"):
        f, cx, cy = params[:3]
        return _intrinsic(f, f, cx, cy)
    if model in ("PINHOLE", "OPENCV", "OPENCV_FISHEYE", "FULL_OPENCV", "FOV", "THIN_PRISM_FISHEYE"):
        return _intrinsic(*params[:4])
    raise ValueError(f"unsupported COLMAP camera model {model!r}")


def _colmap_model_dir(folder: Path) -> Path:
    for d in (folder, folder / "sparse", folder / "sparse" / "0"):
        if (d / "images.bin").exists() or (d / "images.txt").exists():
            return d
    raise FileNotFoundError(f"no COLMAP model (images.bin or images.txt) in {folder}, {folder / 'sparse'} or {folder / 'sparse/0'}")


def _read_colmap_text(model_dir: Path) -> tuple[list[tuple[str, torch.Tensor, torch.Tensor]], np.ndarray | None]:
    """(image name, world-to-camera, intrinsics) per image, and the points, from the text files."""
    cameras = {}
    for row in _read_timestamped(model_dir / "cameras.txt"):
        cameras[row[0]] = _colmap_intrinsic(row[1], [float(v) for v in row[4:]])
    lines = [line for line in (model_dir / "images.txt").read_text().splitlines() if not line.startswith("#")]
    images = []
    for header in lines[0::2]:  # each image is a pose line followed by a 2D-points line
        if header.strip():
            e = header.split()
            qw, qx, qy, qz, tx, ty, tz = (float(v) for v in e[1:8])
            rotation = quaternion_to_matrix(torch.tensor([qx, qy, qz, qw], dtype=torch.float64))
            images.append((e[9], _pose(rotation, torch.tensor([tx, ty, tz], dtype=torch.float64)), cameras[e[8]]))
    points = None
    if (model_dir / "points3D.txt").exists():
        rows = _read_timestamped(model_dir / "points3D.txt")
        points = np.array([[float(v) for v in r[1:4]] for r in rows], dtype=np.float64).reshape(-1, 3)
    return images, points


def _read_colmap_binary(model_dir: Path) -> tuple[list[tuple[str, torch.Tensor, torch.Tensor]], np.ndarray]:
    """The same from ``cameras.bin``, ``images.bin``, ``points3D.bin`` through pycolmap
    (registered images only: the others have no pose; points in id order, as text lists them)."""
    from .colmap import require_pycolmap

    pycolmap = require_pycolmap(f"reading the binary COLMAP model in {model_dir}")
    model = pycolmap.Reconstruction()
    model.read_binary(str(model_dir))
    images = []
    for image in model.images.values():
        if image.has_pose:
            w2c = torch.eye(4, dtype=torch.float64)
            w2c[:3] = torch.from_numpy(image.cam_from_world().matrix())
            camera = model.cameras[image.camera_id]
            images.append((image.name, w2c, _colmap_intrinsic(camera.model.name, [float(v) for v in camera.params])))
    points = np.array([p.xyz for _, p in sorted(model.points3D.items())], dtype=np.float64).reshape(-1, 3)
    return images, points


def read_colmap(folder: Path, stride: int = 1, max_frames: int | None = None) -> list[Scene]:
    """A COLMAP model, binary (``cameras.bin``, ``images.bin``, ``points3D.bin``; needs the
    ``colmap`` extra) or text (``.txt``), in ``folder``, ``folder/sparse`` or
    ``folder/sparse/0``; images in ``folder/images`` (or ``folder``), taken in name order.
    COLMAP stores world-to-camera poses; they are inverted here."""
    model_dir = _colmap_model_dir(folder)
    binary = (model_dir / "images.bin").exists()
    images, points = (_read_colmap_binary if binary else _read_colmap_text)(model_dir)
    images.sort(key=lambda e: e[0])
    images = [images[i] for i in sample_frames(len(images), stride, max_frames)]
    image_dir = folder / "images" if (folder / "images").is_dir() else folder
    return [Scene(name=folder.name, images=[image_dir / name for name, _, _ in images],
                  c2w=torch.stack([torch.linalg.inv(w2c) for _, w2c, _ in images]),
                  intrinsics=torch.stack([K for _, _, K in images]), points=points)]


def read_images(folder: Path, stride: int = 1, max_frames: int | None = None) -> list[Scene]:
    """A plain folder of images: frames only, for agreement with the unpatched model."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    return [Scene(name=folder.name, images=[files[i] for i in sample_frames(len(files), stride, max_frames)])]


READERS = {"7scenes": read_7scenes, "tum": read_tum, "colmap": read_colmap, "images": read_images}


def load_scenes(folder: str | Path, format: str, stride: int = 1, max_frames: int | None = None) -> list[Scene]:
    """The scenes of ``folder`` read as ``format`` (one of :data:`FORMATS`)."""
    if format not in READERS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}; got {format!r}")
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"dataset folder {folder} does not exist")
    return READERS[format](folder, stride=stride, max_frames=max_frames)


def load_depth(path: Path, scale: float) -> torch.Tensor:
    """A depth PNG in metres (0 where the sensor gave nothing, or 65535 in 7-Scenes)."""
    from PIL import Image

    raw = np.asarray(Image.open(path)).astype(np.float64)
    raw[raw >= 65535] = 0
    return torch.from_numpy(raw / scale)
