"""An interactive web viewer of a run: coloured points with a confidence slider and a frame
range, and the camera frusta, served by viser (the ``view`` extra) to a browser; and
:class:`LiveScene`, the viewer of a stream while it runs, which grows a frame at a time."""

from __future__ import annotations

import math
import sys
import time
from typing import Any, Mapping, TextIO

import numpy as np

from . import results

MAX_POINTS = 300_000  # what a browser draws smoothly; a seeded random subset of the pixels
FRAME_POINTS = 5_000  # a live scene's points a frame: 60 frames make MAX_POINTS


def random_result(family: str, seed: int = 0) -> tuple[dict[str, np.ndarray], str]:
    """What ``avggt view --weights random`` shows: the random-weight model of ``family`` (seeded
    with ``seed``) run on 4 random images, as ``avggt run`` would write it; and what the model is."""
    import torch

    from .adapters.registry import family as family_record
    from .inference import predict
    from .testing import random_images
    from .weights import RANDOM, build_model

    patch = family_record(family).patch
    torch.manual_seed(seed)
    model, what = build_model(family, RANDOM)
    images = random_images(1, 4, 6 * patch, 8 * patch)[0]
    arrays = results.to_numpy(predict(model, family, images))
    arrays["images"] = images.numpy()
    return arrays, what


def require_viser() -> None:
    """Raise, saying how to install it, unless viser (the ``view`` extra) can be imported."""
    _viser()


def _viser():
    try:
        import viser
        import viser.transforms
    except ImportError:
        raise ImportError("the viewer needs viser: pip install 'avggt[view]'") from None
    return viser


def serve(result: results.Result, host: str = "127.0.0.1", port: int = 8080, max_points: int = MAX_POINTS,
          seed: int = 0, log: TextIO = sys.stderr) -> Any:
    """Start a viser server showing ``result`` and return it (it serves from background
    threads until ``.stop()``). It binds ``host`` only: the default, 127.0.0.1, admits this
    machine alone; ``0.0.0.0`` shares the viewer with the network.

    The panel has a confidence percentile slider (points under it are hidden; 50 shows what
    the PLY and COLMAP outputs keep), a frame range, the point size and the cameras on or off.
    Frames whose intrinsics are unusable (random weights give negative focals) get no frustum,
    and the panel says so."""
    viser = _viser()
    frames, height, width = results.shape_of(result, "conf")
    sample = results.sample_points(result, None, max_points, seed)  # a frame at a time: a stream's store fits
    points, conf, frame_of = sample.points.astype(np.float32), sample.conf.astype(np.float64), sample.frame
    rgb = (sample.rgb * 255).round().astype(np.uint8)
    rank = np.empty(len(conf))
    rank[np.argsort(conf, kind="stable")] = np.arange(len(conf)) / max(len(conf) - 1, 1) * 100  # percentile of each point
    centre, radius, initial_size = _scale(points, np.zeros(3))

    server = viser.ViserServer(host=host, port=port, verbose=False)
    server.scene.set_up_direction("-y")  # OpenCV axes: y points down
    gui = server.gui
    percentile = gui.add_slider("Confidence percentile", min=0, max=100, step=1, initial_value=50)
    frame_range = gui.add_multi_slider("Frames", min=0, max=max(frames - 1, 1), step=1, initial_value=(0, max(frames - 1, 1)))
    size = gui.add_slider("Point size", min=initial_size / 10, max=initial_size * 10, step=initial_size / 10, initial_value=initial_size)
    show_cameras = gui.add_checkbox("Cameras", initial_value=True)
    status = gui.add_markdown("")
    cloud = server.scene.add_point_cloud("/points", points[:1], rgb[:1], point_size=size.value)

    K = results.intrinsics(result)
    c2w = np.asarray(result["camera_to_world"], dtype=np.float64)
    usable = results.usable_focals(K)
    frusta = {i: _frustum(server, f"/cameras/{i}", K[i], c2w[i], (height, width), _thumbnail(frame["images"]), radius)
              for i, frame in enumerate(results.frames(result, ("images",))) if usable[i]}
    note = "" if usable.all() else f" {int((~usable).sum())} of {frames} frames have unusable intrinsics: no frustum."

    names = [str(n) for n in result["names"]] if "names" in result else [f"frame {i}" for i in range(frames)]

    def update(_=None) -> None:
        first, last = frame_range.value
        keep = (rank >= percentile.value) & (frame_of >= first) & (frame_of <= last)
        cloud.points, cloud.colors, cloud.point_size = points[keep], rgb[keep], size.value
        for i, frustum in frusta.items():
            frustum.visible = show_cameras.value and first <= i <= last
        shown = names[first] if first == last else f"{names[first]} to {names[min(last, frames - 1)]}"
        status.content = f"{int(keep.sum()):,} of {len(points):,} points shown, frames {shown}.{note}"

    for handle in (percentile, frame_range, size, show_cameras):
        handle.on_update(update)
    update()
    _aim(server, centre, radius, c2w[0])
    _announce(server, host, log)
    return server


class LiveScene:
    """A viser server whose scene grows while a stream runs: :meth:`add_frame` adds each frame's
    confident points (at least its own median confidence: the stream's is not known yet; a
    seeded random ``frame_points`` of them) and its camera, and the panel says "N frames, M
    points". Browsers already open see each frame arrive; new ones start behind the first
    camera. Binds ``host`` only, as :func:`serve` does; serves until :meth:`stop`."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, frame_points: int = FRAME_POINTS, seed: int = 0,
                 log: TextIO = sys.stderr) -> None:
        if frame_points < 1:
            raise ValueError(f"frame_points must be a positive integer; got {frame_points}")
        viser = _viser()
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("-y")  # OpenCV axes: y points down
        self.status = self.server.gui.add_markdown("0 frames, 0 points: waiting for the first frame")
        self.frame_points, self.frames, self.points = frame_points, 0, 0
        self._rng = np.random.default_rng(seed)
        self._radius = self._size = 0.0
        _announce(self.server, host, log)

    def add_frame(self, frame: Mapping[str, np.ndarray], name: str | None = None) -> None:
        """Add one frame: its arrays as a stream step gives them and the frame store holds them
        (``points [H, W, 3]``, ``conf [H, W]``, ``images [3, H, W]``, ``camera_to_world [4, 4]``,
        ``intrinsic [3, 3]`` or ``local_points``), ``name`` its input's, shown in the panel."""
        one = {k: np.asarray(v)[None] for k, v in frame.items()}
        sample = results.sample_points(one, max_points=self.frame_points, seed=self._rng)
        points, rgb = sample.points.astype(np.float32), sample.rgb
        c2w = np.asarray(one["camera_to_world"][0], dtype=np.float64)
        if self.frames == 0:  # the scale of the scene, and where new browsers start, from the first frame
            centre, self._radius, self._size = _scale(points, c2w[:3, 3])
            _aim(self.server, centre, self._radius, c2w)
        i = self.frames
        self.server.scene.add_point_cloud(f"/frames/{i}", points, (rgb * 255).round().astype(np.uint8), point_size=self._size)
        K = results.intrinsics(one)[0]
        if results.usable_focals(K):
            _frustum(self.server, f"/cameras/{i}", K, c2w, one["conf"].shape[1:], _thumbnail(one["images"][0]), self._radius)
        self.frames, self.points = self.frames + 1, self.points + len(points)
        plural = "s" if self.frames != 1 else ""
        self.status.content = f"{self.frames:,} frame{plural}, {self.points:,} points" + (f" (the last: {name})" if name else "")

    def stop(self) -> None:
        self.server.stop()


def _scale(points: np.ndarray, empty_centre: np.ndarray) -> tuple[np.ndarray, float, float]:
    """A scene's centre (the points' median; ``empty_centre`` for none), radius (90% of the
    points within it) and point size: about the size at which the points shown at first
    (half of them) would tile a square as wide as the cloud."""
    centre = np.median(points, 0) if len(points) else empty_centre
    radius = float(np.percentile(np.linalg.norm(points - centre, axis=-1), 90)) if len(points) else 1.0
    return centre, radius, 2 * radius / math.sqrt(max(len(points) / 2, 1))


def until_ctrl_c() -> None:
    """Block while the viewer's server threads serve, until Ctrl-C (which ends it quietly)."""
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass


def _thumbnail(image: np.ndarray) -> np.ndarray:
    """A frame's ``[3, H, W]`` image in [0, 1] -> a uint8 image about 64 pixels across, for its frustum."""
    rgb = results.colors({"images": image[None]})[0]
    height, width = rgb.shape[:2]
    return (rgb[:: max(height // 64, 1), :: max(width // 64, 1)] * 255).astype(np.uint8)


def _frustum(server: Any, name: str, K: np.ndarray, c2w: np.ndarray, size: tuple[int, int], thumbnail: np.ndarray,
             radius: float) -> Any:
    """A green camera frustum at ``c2w`` with the field of view of ``K`` on an image of ``size``
    (height, width) pixels, showing ``thumbnail``."""
    viser = _viser()
    height, width = size
    return server.scene.add_camera_frustum(
        name, fov=2 * math.atan(height / (2 * K[1, 1])), aspect=width / height, scale=0.1 * radius, image=thumbnail,
        wxyz=viser.transforms.SO3.from_matrix(c2w[:3, :3]).wxyz, position=c2w[:3, 3], color=(0, 160, 0))


def _aim(server: Any, centre: np.ndarray, radius: float, c2w: np.ndarray) -> None:
    """Start new browsers behind the camera ``c2w``, looking at ``centre`` from far enough to see ``radius``."""
    server.initial_camera.look_at = tuple(centre)
    server.initial_camera.position = tuple(centre - 2.5 * radius * c2w[:3, 2] - 0.5 * radius * c2w[:3, 1])
    server.initial_camera.up = tuple(-c2w[:3, 1])


def _announce(server: Any, host: str, log: TextIO) -> None:
    reach = "this machine only" if host in ("127.0.0.1", "localhost", "::1") else "other machines too"
    print(f"avggt view: http://{host}:{server.get_port()} (bound to {host}: {reach}; --host changes it); Ctrl-C stops",
          file=log, flush=True)
