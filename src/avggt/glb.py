"""A run's scene as a glTF binary (``.glb``), the format VGGT's, Depth Anything 3's and
MapAnything's own demos write and any 3D viewer (a browser's three.js, Blender) opens: the
confident points in their pixels' colours and one wire frustum a camera, in the world frame
of the result (no axis flipped). Written with trimesh (the ``glb`` extra)."""

from __future__ import annotations

import math
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from . import results

FRUSTUM_COLOR = (0, 160, 0, 255)  # the viewer's frustum green
NOMINAL_FOV = math.radians(60)  # the vertical field of view drawn for a camera whose focal length is unusable
FRUSTUM_SCALE = 0.05  # a frustum's depth, as a share of the scene's size (the box of the middle 90% of the points and the cameras)


def require_trimesh() -> ModuleType:
    try:
        import trimesh
    except ImportError:
        raise ImportError("writing a .glb needs trimesh: pip install 'avggt[glb]'") from None
    return trimesh


def frustum_segments(camera_to_world: np.ndarray, fov_y: float, aspect: float, depth: float) -> np.ndarray:
    """``[8, 2, 3]`` line segments of a camera's frustum in world coordinates: from the centre
    to the four corners of the image plane at ``depth`` along the view, and the plane's four
    edges (OpenCV axes: the camera looks along +z, y down)."""
    half_h = depth * math.tan(fov_y / 2)
    half_w = half_h * aspect
    corners = np.array([[-half_w, -half_h, depth], [half_w, -half_h, depth], [half_w, half_h, depth], [-half_w, half_h, depth]])
    rotation, centre = camera_to_world[:3, :3], camera_to_world[:3, 3]
    world = corners @ rotation.T + centre
    rays = [(centre, c) for c in world]
    edges = [(world[i], world[(i + 1) % 4]) for i in range(4)]
    return np.array(rays + edges, dtype=np.float64)


def _scene_size(points: np.ndarray, centres: np.ndarray) -> float:
    """The diagonal of the box that holds the middle 90% of ``points`` (a few far-off points
    left out) and every finite camera centre; 1 for an empty scene."""
    boxes = [centres[np.isfinite(centres).all(-1)]]
    if len(points):
        boxes.append(np.percentile(points, [5, 95], axis=0))
    corners = np.concatenate(boxes)
    size = float(np.linalg.norm(corners.max(0) - corners.min(0))) if len(corners) else 0.0
    return size if size > 0 else 1.0


def write_glb(path: str | Path, result: results.Result, quantile: float | results.Cut = results.CONF_QUANTILE) -> dict[str, Any]:
    """Write ``result``'s scene to ``path``: a point cloud (``points``, the points
    :func:`avggt.results.confident` keeps, as the PLY and COLMAP outputs do) and, where the
    result has cameras, a frustum ``camera_<i>`` for each, at its intrinsics' vertical field of
    view (:data:`NOMINAL_FOV` where its focal lengths are unusable, as random weights give).
    Returns the counts written: ``points``, ``cameras`` and ``nominal`` (frusta drawn at the
    nominal field of view), and ``kept``: the points in words (:func:`avggt.results.kept_words`).
    The points are read a frame at a time: a stream's store of any length takes the memory of
    the confident points alone."""
    trimesh = require_trimesh()
    sample = results.sample_points(result, quantile)
    points = sample.points.astype(np.float32)
    rgb = (sample.rgb * 255).round().astype(np.uint8)
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.PointCloud(points, colors=rgb), geom_name="points", node_name="points")
    counts: dict[str, Any] = {"points": len(points), "kept": sample.words(), "cameras": 0, "nominal": 0}
    if "camera_to_world" in result and results.has_intrinsics(result):
        frames, height, width = results.shape_of(result, "conf")
        focal = results.intrinsics(result)[:, 1, 1]
        c2w = np.asarray(result["camera_to_world"], dtype=np.float64)
        depth = FRUSTUM_SCALE * _scene_size(points, c2w[:, :3, 3])
        for i in range(frames):
            usable = bool(np.isfinite(focal[i]) and focal[i] > 0)
            fov = 2 * math.atan(height / (2 * focal[i])) if usable else NOMINAL_FOV
            segments = frustum_segments(c2w[i], fov, width / height, depth)
            if not np.isfinite(segments).all():
                continue
            lines = trimesh.load_path(segments)
            lines.colors = np.tile(np.array(FRUSTUM_COLOR, dtype=np.uint8), (len(lines.entities), 1))
            scene.add_geometry(lines, geom_name=f"camera_{i}", node_name=f"camera_{i}")
            counts["cameras"] += 1
            counts["nominal"] += not usable
    with results.atomic_output(path) as tmp:
        tmp.write_bytes(scene.export(file_type="glb"))
    return counts
