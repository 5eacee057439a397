"""A stream's outputs on disk as they come: :class:`FrameStore`, one frame appended at a time
to a Zarr v3 folder (the ``stream`` extra), readable while it grows and after a crash.

Why Zarr: a Zarr directory store is plain files, one a chunk plus a small JSON document a
node, and zarr-python (3.1.3 and later) writes every one of them to a temporary file and
renames it into place. With one frame a chunk along the frame axis, appending a frame writes
that frame's chunks (new files; nothing written before is touched again; the arrays'
small metadata is rewritten when their length doubles); the frame count is then written,
last, into the group's metadata
(``attributes.frames``), itself renamed into place. A process killed at any instant (``kill
-9``, the OOM killer, Ctrl-C) therefore leaves every file whole, and a reader sees frames
``0 .. frames-1`` complete, with their input names: at most the frames appended since the
last :meth:`FrameStore.flush` are lost (``flush_every`` of them, 1 by default). HDF5 keeps
everything in one file whose internal structures an interrupted write can corrupt unless the
writer runs in SWMR mode (and even then a crashed writer's file needs ``h5clear`` before it
opens), so it is the worse fit for "killed at any moment". Nothing is fsynced: a power cut
or an OS crash keeps what the OS had written back.

zarr 3 needs Python 3.11 or later; on 3.10 the store (and only it) is unavailable, with a
message saying so.

>>> store = FrameStore.create("run.zarr", settings='{"model": "streamvggt"}')  # doctest: +SKIP
>>> store.append({"depth": depth, "points": points, ...}, name="clip.mp4_0000.png")   # doctest: +SKIP
>>> FrameStore.open("run.zarr").write_npz("run.npz")   # the single npz, a frame at a time  # doctest: +SKIP
"""

from __future__ import annotations

import shutil
from pathlib import Path
from types import ModuleType
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from . import results

FORMAT = "avggt frames 1"  # the group attribute that marks a store this module wrote
EXTRA = ("names", "settings")  # what a store holds besides its per-frame arrays, as the npz names them


def require_zarr() -> ModuleType:
    """The zarr module (3.1.3 or later: atomic writes), or an ImportError saying how to get it."""
    try:
        import zarr
    except ImportError:
        raise ImportError("the frame store needs zarr 3.1.3 or later (Python 3.11 or later): pip install 'avggt[stream]'") from None
    if tuple(int(p) for p in zarr.__version__.split(".")[:3] if p.isdigit()) < (3, 1, 3):
        raise ImportError(f"the frame store needs zarr 3.1.3 or later (it writes each file atomically); found {zarr.__version__}: "
                          "pip install 'avggt[stream]'")
    return zarr


def is_store(path: str | Path) -> bool:
    """Whether ``path`` is a folder holding a Zarr group (a :class:`FrameStore`, or another)."""
    return Path(path).is_dir() and (Path(path) / "zarr.json").is_file()


class FrameStore(Mapping[str, np.ndarray]):
    """A stream's per-frame arrays in a Zarr folder, frame first, one frame a chunk, and the
    input name of each frame. As a mapping it reads like the npz :func:`avggt.results.load_result`
    returns (``store["points"]`` is every frame's, ``store["names"]``, ``store["settings"]``),
    so every result view takes it; :meth:`iter_frames` reads one frame at a time instead."""

    def __init__(self, group: Any, path: Path, writable: bool, flush_every: int = 1) -> None:
        self._group, self.path, self._writable, self.flush_every = group, path, writable, flush_every
        self._arrays = {k: group[k] for k in group.attrs.get("arrays", [])}
        self._frames = self._pending = int(group.attrs.get("frames", 0))  # committed; appended
        self._names_array = group["names"] if "names" in group else None

    @classmethod
    def create(cls, path: str | Path, settings: str | None = None, flush_every: int = 1, overwrite: bool = False) -> FrameStore:
        """An empty store at ``path`` (a new folder; an existing one is refused unless
        ``overwrite``, which removes it first). ``settings``: the JSON the npz keeps as
        ``settings``. The frame count is committed every ``flush_every`` appends (and by
        :meth:`flush` / :meth:`close`): a crash loses at most that many frames."""
        if flush_every < 1:
            raise ValueError(f"flush_every must be a positive integer; got {flush_every}")
        zarr = require_zarr()
        path = Path(path)
        if path.exists():
            if not overwrite:
                raise FileExistsError(f"{path} exists; give a new path for the frame store, or remove it")
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        group = zarr.open_group(str(path), mode="w-")
        group.attrs.update({"format": FORMAT, "frames": 0, "arrays": [], "settings": settings})
        return cls(group, path, writable=True, flush_every=flush_every)

    @classmethod
    def open(cls, path: str | Path) -> FrameStore:
        """The store at ``path``, read-only: its committed frames (after a crash, those up to
        the last flush)."""
        zarr = require_zarr()
        path = Path(path)
        if not is_store(path):
            raise FileNotFoundError(f"{path} is not a frame store (no zarr.json in a folder there)")
        group = zarr.open_group(str(path), mode="r")
        if group.attrs.get("format") != FORMAT:
            raise ValueError(f"{path} is a Zarr group but not an avggt frame store (format {group.attrs.get('format')!r})")
        return cls(group, path, writable=False)

    def append(self, frame: Mapping[str, np.ndarray], name: str) -> None:
        """Append one frame's arrays (the same keys, shapes and dtypes every frame; the first
        frame sets them) and its input ``name``. Committed at the next flush."""
        if not self._writable:
            raise ValueError(f"{self.path} was opened read-only: FrameStore.create makes a store to append to")
        frame = {k: np.asarray(v) for k, v in frame.items()}
        if not self._arrays:
            self._start(frame)
        expected = {k: f"{list(a.shape[1:])} {np.dtype(a.dtype)}" for k, a in self._arrays.items()}
        given = {k: f"{list(v.shape)} {v.dtype}" for k, v in frame.items()}
        if given != expected:
            wrong = sorted(k for k in expected.keys() | given.keys() if expected.get(k) != given.get(k))
            raise ValueError(f"frame {len(self)} of {self.path} differs from the first frame in {', '.join(wrong)}: "
                             + "; ".join(f"{k}: {given.get(k)} given, {expected.get(k)} stored" for k in wrong))
        count = self._pending  # a failed append (a full disk) is written again at the same index
        for array in (*self._arrays.values(), self._names_array):
            if array.shape[0] <= count:  # room for twice the frames: a metadata rewrite only every doubling
                array.resize((max(2 * count, 1), *array.shape[1:]))
        for key, value in frame.items():
            self._arrays[key][count] = value
        self._names_array[count] = str(name)
        self._pending = count + 1
        if self._pending - self._frames >= self.flush_every:
            self.flush()

    def _start(self, frame: dict[str, np.ndarray]) -> None:
        for key in EXTRA:
            if key in frame:
                raise ValueError(f"{key!r} is the store's own (the input names and settings); name the frame's array otherwise")
        for key, value in frame.items():
            self._arrays[key] = self._group.create_array(key, shape=(0, *value.shape), chunks=(1, *value.shape), dtype=value.dtype)
        self._names_array = self._group.create_array("names", shape=(0,), chunks=(1,), dtype=str)
        self._group.attrs["arrays"] = list(frame)

    def flush(self) -> None:
        """Commit the frames appended so far: written last, so a reader never counts a frame
        whose chunks are not all on disk."""
        if self._writable and self._pending != self._frames:
            self._group.attrs["frames"] = self._pending
            self._frames = self._pending

    def close(self) -> None:
        """Commit what was appended (a store needs no closing otherwise)."""
        self.flush()

    def __enter__(self) -> FrameStore:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __len__(self) -> int:
        return self._frames

    @property
    def names(self) -> list[str]:
        """The input name of each committed frame (the file, or ``<video>_<index>.png``)."""
        return [] if self._names_array is None else [str(n) for n in self._names_array[: len(self)]]

    @property
    def settings(self) -> str | None:
        return self._group.attrs.get("settings")

    def frame(self, i: int) -> dict[str, np.ndarray]:
        """Frame ``i``'s arrays."""
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} of a store of {len(self)} frames")
        return {k: a[i] for k, a in self._arrays.items()}

    def iter_frames(self, keys: Iterable[str] | None = None) -> Iterator[dict[str, np.ndarray]]:
        """Each committed frame's arrays ``keys`` (all by default) in turn, one frame in memory."""
        keys = list(self._arrays) if keys is None else list(keys)
        for i in range(len(self)):
            yield {k: self._arrays[k][i] for k in keys}

    def _frames_of(self, key: str) -> Iterator[np.ndarray]:
        array = self._arrays[key]
        for i in range(len(self)):
            yield array[i]

    def __getitem__(self, key: str) -> np.ndarray:
        if key == "names":
            return np.array(self.names)
        if key == "settings" and self.settings is not None:
            return np.array(self.settings)
        if key not in self._arrays:
            raise KeyError(key)
        return self._arrays[key][: len(self)]

    def __contains__(self, key: object) -> bool:
        """Without reading an array (Mapping's own ``in`` would read it whole)."""
        return key in self._arrays or key == "names" or (key == "settings" and self.settings is not None)

    def shape(self, key: str) -> tuple[int, ...]:
        """The shape ``store[key]`` has, its committed frames first, without reading it."""
        if key not in self._arrays:
            raise KeyError(key)
        return (len(self), *self._arrays[key].shape[1:])

    def __iter__(self) -> Iterator[str]:
        yield from self._arrays
        yield "names"
        if self.settings is not None:
            yield "settings"

    def write_npz(self, path: str | Path) -> Path:
        """The committed frames as the single ``.npz`` ``avggt run`` writes (``np.load`` reads
        it as if ``np.savez_compressed`` had written the stacked arrays), a frame at a time and
        atomically (:func:`avggt.results.write_npz_members`)."""
        count = len(self)
        members = [(k, a.dtype, (count, *a.shape[1:]), self._frames_of(k)) for k, a in self._arrays.items()]
        for key in EXTRA:
            if key in self:
                value = self[key]
                members.append((key, value.dtype, value.shape, [value]))
        return results.write_npz_members(path, members)


def load_result(path: str | Path) -> Mapping[str, np.ndarray]:
    """What ``avggt view``, ``--ply`` and ``--colmap`` read: a frame store (a folder) opened
    lazily, else the ``.npz`` (:func:`avggt.results.load_result`); checked for the keys the
    views need either way."""
    if Path(path).is_dir():
        store = FrameStore.open(path)
        results.check_result(store, path)
        return store
    return results.load_result(path)
