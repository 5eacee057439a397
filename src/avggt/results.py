"""What ``avggt run`` writes (one scene's outputs as numpy arrays) and the views of it that the
PLY, COLMAP, preview and viewer outputs share: confident points, colours, cameras; and how
every output reaches its path (:func:`atomic_output`: a temporary file beside it, then a
rename, so an interrupted write leaves the earlier file as it was).

A result is a mapping of arrays with the frame first: the arrays of an ``.npz``, or a
:class:`avggt.framestore.FrameStore`, whose ``iter_frames`` lets the PLY writer take one
frame at a time (:func:`frames`)."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import shutil
import tempfile
import uuid
import zipfile
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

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
    check_result(result, path)
    return result


def check_result(result: Result, path: str | Path) -> Result:
    """``result`` (read from ``path``) holds the keys the views need; a clear error otherwise."""
    missing = [k for k in REQUIRED if k not in result]
    if missing:
        raise ValueError(f"{path} lacks {', '.join(missing)}: write it with 'avggt run'")
    if not has_intrinsics(result):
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


def kept_words(kept: int, finite: int, constant: bool) -> str:
    """What :func:`confident` kept, in words: ``kept`` of the ``finite`` points and the rule
    that chose them (every finite point where the confidence is one value everywhere)."""
    if constant:
        return f"{kept:,} points: all the finite ones, the confidence being one value everywhere"
    return f"{kept:,} of {finite:,} points, confidence at least its median"


def colors(result: Result) -> np.ndarray:
    """``[S, H, W, 3]`` colours in [0, 1] of every point: its pixel in the input image."""
    return np.clip(np.asarray(result["images"], dtype=np.float32).transpose(0, 2, 3, 1), 0, 1)


def has_intrinsics(result: Result) -> bool:
    """Whether ``result`` gives its cameras' intrinsics: the model's own (``intrinsic``) or
    camera-frame points to fit them from (``local_points``)."""
    return "intrinsic" in result or "local_points" in result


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
    if not has_intrinsics(result):
        missing.append("'intrinsic' (or 'local_points' to fit it from)")
    if missing:
        raise ValueError(f"{purpose} needs cameras, and this model's outputs have no {' nor '.join(missing)}: they hold "
                         f"{', '.join(sorted(k for k in result if k not in ('images', 'names', 'settings')))}")


def usable_focals(K: np.ndarray) -> np.ndarray:
    """Bool ``[...]``: whether the intrinsics ``K [..., 3, 3]`` have finite, positive focal
    lengths (random weights give others, which no frustum or COLMAP camera can take)."""
    focal = np.stack([K[..., 0, 0], K[..., 1, 1]], -1)
    return np.isfinite(focal).all(-1) & (focal > 0).all(-1)


def check_cameras(K: np.ndarray) -> None:
    """Refuse cameras no viewer or COLMAP tool can use: non-finite or non-positive focal lengths."""
    bad = ~usable_focals(K)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{int(bad.sum())} of {len(K)} frames have unusable focal lengths (frame {i}: fx={K[i, 0, 0]:.4g}, "
                         f"fy={K[i, 1, 1]:.4g}); cameras need finite positive focals (random weights give such cameras)")


PLY_RECORD = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray) -> None:
    """A binary little-endian PLY of ``points [N, 3]`` with ``colors [N, 3]`` in [0, 1]."""
    write_ply_parts(path, [(points, colors)])


def write_ply_parts(path: str | Path, parts: Iterable[tuple[np.ndarray, np.ndarray]]) -> int:
    """One PLY of the ``(points [N, 3], colors [N, 3] in [0, 1])`` pairs of ``parts`` in turn
    (a frame at a time: only one part is in memory); returns the number of points.

    The format is a short header and one packed record per point, so no PLY library is needed.
    The header holds the count, known at the end: the records go to a temporary file first."""
    count = 0
    with atomic_output(path) as tmp, tempfile.TemporaryFile(dir=tmp.parent) as body:
        for points, colors in parts:
            points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
            rgb = (np.clip(np.asarray(colors, dtype=np.float32).reshape(-1, 3), 0, 1) * 255).round().astype(np.uint8)
            data = np.empty(len(points), dtype=PLY_RECORD)
            for i, axis in enumerate("xyz"):
                data[axis] = points[:, i]
            for i, channel in enumerate(("red", "green", "blue")):
                data[channel] = rgb[:, i]
            body.write(data.tobytes())
            count += len(points)
        header = (
            "ply\nformat binary_little_endian 1.0\n"
            f"element vertex {count}\n"
            "property float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
        )
        with open(tmp, "wb") as fh:
            fh.write(header.encode("ascii"))
            body.seek(0)
            shutil.copyfileobj(body, fh)
    return count


def frames(result: Result, keys: Iterable[str]) -> Iterator[dict[str, np.ndarray]]:
    """The arrays ``keys`` of each frame of ``result`` in turn: a store's own ``iter_frames``
    (read from disk a frame at a time), else slices of the arrays in memory."""
    keys = list(keys)
    if hasattr(result, "iter_frames"):
        yield from result.iter_frames(keys)
        return
    for i in range(len(result["conf"])):
        yield {k: np.asarray(result[k][i]) for k in keys}


def shape_of(result: Result, key: str) -> tuple[int, ...]:
    """``result[key]``'s shape, without reading a store's array."""
    return result.shape(key) if hasattr(result, "shape") else np.shape(result[key])


@dataclasses.dataclass
class PointSample:
    """Points of a result chosen by :func:`sample_points`, in frame order: where they are
    (``frame``, ``row``, ``col``), ``points [N, 3]``, ``conf [N]``, ``rgb [N, 3]`` in [0, 1];
    ``kept`` the points the rule kept before the subset was drawn, of ``finite``, and whether
    the finite confidences are one value (``constant``)."""

    frame: np.ndarray
    row: np.ndarray
    col: np.ndarray
    points: np.ndarray
    conf: np.ndarray
    rgb: np.ndarray
    kept: int
    finite: int
    constant: bool

    def words(self) -> str:
        """:func:`kept_words` of the points the rule kept (before any subset)."""
        return kept_words(self.kept, self.finite, self.constant)


@dataclasses.dataclass(frozen=True)
class Cut:
    """A result's confidence rule found once (:func:`confidence_cut`), for the views that keep
    its confident points to share: the ``threshold`` (``None`` where no point is finite), the
    ``finite`` count, and whether the finite confidences are one value (``constant``)."""

    threshold: Any
    finite: int
    constant: bool


def confidence_cut(result: Result, quantile: float = CONF_QUANTILE) -> Cut:
    """The ``quantile`` of ``result``'s finite confidences, found a frame at a time (three
    passes; :func:`_threshold`), as a :class:`Cut` that every view of ``result`` can take in
    place of ``quantile``, so several outputs of one long stream read its store once for it."""
    return Cut(*_threshold(result, quantile))


def sample_points(result: Result, quantile: float | Cut | None = CONF_QUANTILE, max_points: int | None = None,
                  seed: int | np.random.Generator = 0) -> PointSample:
    """The finite points of ``result`` whose confidence is at least its ``quantile`` (or a
    :class:`Cut` of it; every finite one with ``None``), at most ``max_points`` of them (a
    seeded random subset: ``np.random.default_rng(seed).choice`` of their frame-major indices,
    sorted), read a frame at a time, so a store of any length fits in memory: the same points
    as :func:`confident` and the subset of its ``np.nonzero``."""
    if max_points is not None and max_points < 1:
        raise ValueError(f"max_points must be positive; got {max_points}")
    cut = quantile if isinstance(quantile, Cut) or quantile is None else confidence_cut(result, quantile)
    threshold = None if cut is None else cut.threshold
    pick = starts = None
    if max_points is not None:  # a pass to count the kept points, so the subset is drawn over all of them
        counts = [int(_kept_in(frame, threshold).sum()) for frame in frames(result, ("points", "conf"))]
        if sum(counts) > max_points:
            pick = np.sort(np.random.default_rng(seed).choice(sum(counts), max_points, replace=False))
            starts = np.cumsum([0, *counts])
    kept = 0
    chosen = [(np.zeros(0, np.int64),) * 3 + (np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros((0, 3), np.float32))]
    for i, frame in enumerate(frames(result, ("points", "conf", "images"))):
        row, col = np.nonzero(_kept_in(frame, threshold))
        kept += len(row)
        if pick is not None:
            mine = pick[(pick >= starts[i]) & (pick < starts[i + 1])] - starts[i]
            row, col = row[mine], col[mine]
        rgb = colors({"images": frame["images"][None]})[0][row, col]
        chosen.append((np.full(len(row), i), row, col, frame["points"][row, col], frame["conf"][row, col], rgb))
    frame_of, row, col, points, conf, rgb = (np.concatenate(parts) for parts in zip(*chosen))
    return PointSample(frame_of, row, col, points, conf, rgb, kept, kept if cut is None else cut.finite,
                       False if cut is None else cut.constant)


def _kept_in(frame: dict[str, np.ndarray], threshold: Any) -> np.ndarray:
    """Bool ``[H, W]`` of one frame: its point and confidence finite, the confidence at least
    ``threshold`` (every finite one with ``None``)."""
    keep = np.isfinite(frame["points"]).all(-1) & np.isfinite(frame["conf"])
    return keep if threshold is None else keep & (frame["conf"] >= threshold)


def write_confident_ply(path: str | Path, result: Result, quantile: float | Cut = CONF_QUANTILE) -> str:
    """The PLY of :func:`confident`'s points of ``result`` in their colours, read a frame at a
    time (a store of any length fits in memory: three passes find the threshold, unless a
    :class:`Cut` is given, one writes); returns :func:`kept_words`. Equal to
    ``write_ply(path, points[keep], colors[keep])``."""
    threshold, finite, constant = dataclasses.astuple(quantile if isinstance(quantile, Cut) else confidence_cut(result, quantile))
    kept = [0]

    def parts() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for frame in frames(result, ("points", "conf", "images")):
            keep = _kept_in(frame, threshold)
            kept[0] += int(keep.sum())
            yield frame["points"][keep], colors({"images": frame["images"][None]})[0][keep]

    write_ply_parts(path, parts())
    return kept_words(kept[0], finite, constant)


def _threshold(result: Result, quantile: float) -> tuple[Any, int, bool]:
    """``np.quantile`` of the finite confidences of ``result`` (where its point is finite too),
    found exactly a frame at a time: two 16-bit radix-select passes over the float32 bits find
    the two order statistics the quantile lies between, and ``np.quantile`` of those two at the
    same fraction gives numpy's own rounding. Also the finite count and whether the finite
    confidences are all one value. ``None`` as the threshold where no point is finite."""
    if not 0 <= quantile <= 1:
        raise ValueError(f"quantile must be in [0, 1]; got {quantile}")

    def keys() -> Iterator[np.ndarray]:
        for frame in frames(result, ("points", "conf")):
            conf = np.asarray(frame["conf"], dtype=np.float32)
            finite = np.isfinite(frame["points"]).all(-1) & np.isfinite(conf)
            bits = conf[finite].view(np.uint32)  # float order as unsigned order: negatives flipped, positives' sign bit set
            yield np.where(bits >> 31 == 1, ~bits, bits | np.uint32(0x80000000))

    count, low, high = 0, None, None
    for key in keys():
        count += len(key)
        if len(key):
            low = key.min() if low is None else min(low, key.min())
            high = key.max() if high is None else max(high, key.max())
    if count == 0:
        return None, 0, False
    virtual = quantile * (count - 1)
    ranks = [int(np.floor(virtual)), min(int(np.floor(virtual)) + 1, count - 1)]
    prefixes: list[Any] = [None, None]  # the high digits found so far of each rank's key
    for shift in (16, 0):
        hist = np.zeros((2, 1 << 16), dtype=np.int64)
        for key in keys():
            for j, prefix in enumerate(prefixes):
                part = key if prefix is None else key[key >> 16 == prefix]
                hist[j] += np.bincount((part >> shift) & 0xFFFF, minlength=1 << 16)
        for j in range(2):
            cum = np.cumsum(hist[j])
            digit = int(np.searchsorted(cum, ranks[j], side="right"))
            ranks[j] -= int(cum[digit - 1]) if digit else 0
            prefixes[j] = digit if prefixes[j] is None else (prefixes[j] << 16) | digit
    values = _from_keys(np.array(prefixes, dtype=np.uint32))
    threshold = np.quantile(values, virtual - math.floor(virtual))  # python floats, as np.quantile's own fraction
    low, high = _from_keys(np.array([low, high], dtype=np.uint32))
    return threshold, count, bool(low == high)  # -0.0 == 0.0, as np.ptp has it


def _from_keys(keys: np.ndarray) -> np.ndarray:
    """The float32 values of radix-select keys (the inverse of the map in :func:`_threshold`)."""
    return np.where(keys >> 31 == 1, keys & np.uint32(0x7FFFFFFF), ~keys).astype(np.uint32).view(np.float32)


def to_numpy(outputs: dict[str, Any]) -> dict[str, np.ndarray]:
    return {k: v.detach().float().cpu().numpy() for k, v in outputs.items() if torch.is_tensor(v)}


def write_npz(path: str | Path, arrays: Mapping[str, np.ndarray]) -> Path:
    """``arrays`` as a compressed ``.npz`` at ``path`` (``np.savez_compressed``), written atomically."""
    with atomic_output(path) as tmp:
        np.savez_compressed(tmp, **arrays)
    return Path(path)


def write_npz_members(path: str | Path, members: Iterable[tuple[str, np.dtype, tuple[int, ...], Iterable[np.ndarray]]]) -> Path:
    """A compressed ``.npz`` that ``np.load`` reads as ``np.savez_compressed`` wrote it, each
    member written from pieces: ``(name, dtype, shape, pieces)``, whose pieces are the array's
    C-order blocks along its first axis (one frame each), so no array is ever held whole."""
    with atomic_output(path) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, dtype, shape, pieces in members:
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": tuple(shape)}
                np.lib.format.write_array_header_2_0(member, header)
                written = 0
                for piece in pieces:
                    piece = np.ascontiguousarray(piece, dtype=dtype)
                    member.write(piece.tobytes())
                    written += piece.size
                if written != int(np.prod(shape)):
                    raise ValueError(f"npz member {name!r}: pieces gave {written} values, its shape {tuple(shape)} needs {int(np.prod(shape))}")
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    """``text`` (UTF-8) at ``path``, written atomically (:func:`atomic_output`)."""
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def save_figure(fig: Any, path: str | Path, **savefig: Any) -> Path:
    """A matplotlib figure written to ``path`` atomically (:func:`atomic_output`: an earlier
    picture there stays until this one is whole), then closed."""
    import matplotlib.pyplot as plt

    try:
        with atomic_output(path) as tmp:
            fig.savefig(tmp, **savefig)
    finally:
        plt.close(fig)
    return Path(path)


@contextlib.contextmanager
def atomic_output(path: str | Path, folder: bool = False) -> Iterator[Path]:
    """A temporary path beside ``path`` (same folder and suffix, so format-by-suffix writers
    such as ``np.savez`` and ``savefig`` keep working) to write to; on success it is fsynced
    and renamed over ``path`` (``os.replace``: readers see the old file or the new, never a
    part). On any failure the temporary file is removed, the earlier file at ``path`` is left
    as it was, and an ``OSError`` says which path could not be written.

    ``folder=True``: the temporary path is a folder (COLMAP's model); the earlier folder is
    moved aside only once the new one is complete, then the new one renamed in and the old
    one removed."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    if folder:
        tmp.mkdir()
    try:
        yield tmp
        _fsync(tmp)
        if folder and path.is_dir():
            old = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.old")
            os.replace(path, old)
            try:
                os.replace(tmp, path)
            except BaseException:
                os.replace(old, path)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
        _fsync(path.parent)
    except BaseException as err:
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        if isinstance(err, OSError):  # the temporary name would only confuse: say the user's path
            why = f"[Errno {err.errno}] {err.strerror}" if err.errno and err.strerror else str(err)
            failure = OSError(f"could not write {path}: {why}")
            failure.errno = err.errno
            raise failure from err
        raise


def _fsync(path: Path) -> None:
    """Flush ``path`` (a file, or a folder's entries and files) to the disk."""
    targets = [path] if not path.is_dir() else [*(p for p in path.rglob("*") if p.is_file()), path]
    for target in targets:
        fd = os.open(target, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
