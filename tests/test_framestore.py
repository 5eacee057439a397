"""The frame store: frames appended read back exactly, with their names; the npz assembled from
it equal to the one written from the stacked arrays; a writer killed with SIGKILL mid-stream
leaves a store whose committed frames all read back correctly."""

import io
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

pytest.importorskip("zarr", minversion="3.1.3", reason="the frame store needs zarr 3.1.3 (the stream extra; Python 3.11+)")

from avggt import results  # noqa: E402
from avggt.framestore import FrameStore, load_result  # noqa: E402


def frame(i, height=7, width=9):
    """Frame ``i``'s stand-in arrays, a function of ``i`` alone (so another process makes the same)."""
    rng = np.random.default_rng(i)
    return {"extrinsic": rng.normal(size=(3, 4)).astype(np.float32), "camera_to_world": rng.normal(size=(4, 4)).astype(np.float32),
            "intrinsic": rng.normal(size=(3, 3)).astype(np.float32), "depth": rng.random((height, width, 1)).astype(np.float32),
            "depth_conf": rng.random((height, width)).astype(np.float32), "points": rng.normal(size=(height, width, 3)).astype(np.float32),
            "conf": rng.random((height, width)).astype(np.float32), "images": rng.random((3, height, width)).astype(np.float32)}


def test_frames_read_back_exactly_with_their_names(tmp_path):
    frames = [frame(i) for i in range(6)]
    with FrameStore.create(tmp_path / "s.zarr", settings='{"stream": true}', flush_every=4) as store:
        for i, f in enumerate(frames):
            store.append(f, name=f"clip.mp4_{i:04d}.png")
        assert len(store) == 4  # committed every 4; the rest on close
    store = FrameStore.open(tmp_path / "s.zarr")
    assert len(store) == 6 and store.names == [f"clip.mp4_{i:04d}.png" for i in range(6)]
    assert store.settings == '{"stream": true}'
    for i, f in enumerate(store.iter_frames()):
        assert f.keys() == frames[i].keys()
        for k, v in f.items():
            assert v.dtype == frames[i][k].dtype and np.array_equal(v, frames[i][k]), (i, k)
    stacked = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
    for k in stacked:
        assert np.array_equal(store[k], stacked[k])
    assert np.array_equal(store.frame(5)["points"], frames[5]["points"])
    with pytest.raises(IndexError, match="frame 6 of a store of 6"):
        store.frame(6)
    with pytest.raises(ValueError, match="opened read-only"):
        store.append(frames[0], "x")


def test_a_frame_unlike_the_first_is_refused_by_name(tmp_path):
    store = FrameStore.create(tmp_path / "s.zarr")
    store.append(frame(0), "a")
    with pytest.raises(ValueError, match=r"frame 1 of .* differs from the first frame in depth, depth_conf, images: depth: \[7, 10, 1\] float32 given, \[7, 9, 1\] float32 stored"):
        store.append(frame(1, width=10) | {"points": frame(1)["points"], "conf": frame(1)["conf"]}, "b")
    with pytest.raises(FileExistsError, match="exists; give a new path"):
        FrameStore.create(tmp_path / "s.zarr")
    assert len(FrameStore.open(tmp_path / "s.zarr")) == 1


def test_the_npz_from_the_store_is_the_npz_of_the_stacked_arrays(tmp_path):
    frames = [frame(i) for i in range(5)]
    store = FrameStore.create(tmp_path / "s.zarr", settings='{"model": "streamvggt"}')
    for i, f in enumerate(frames):
        store.append(f, f"{i}.png")
    stacked = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
    stacked["names"] = np.array([f"{i}.png" for i in range(5)])
    stacked["settings"] = np.array('{"model": "streamvggt"}')
    results.write_npz(tmp_path / "whole.npz", stacked)
    FrameStore.open(tmp_path / "s.zarr").write_npz(tmp_path / "assembled.npz")
    with np.load(tmp_path / "whole.npz") as whole, np.load(tmp_path / "assembled.npz") as assembled:
        assert sorted(whole.files) == sorted(assembled.files)
        for k in whole.files:
            assert assembled[k].dtype == whole[k].dtype and assembled[k].shape == whole[k].shape
            assert assembled[k].tobytes() == whole[k].tobytes(), k


def test_views_read_a_store_as_they_read_an_npz(tmp_path):
    frames = [frame(i) for i in range(3)]
    store = FrameStore.create(tmp_path / "s.zarr")
    for i, f in enumerate(frames):
        store.append(f, f"{i}.png")
    store.write_npz(tmp_path / "r.npz")
    lazy, loaded = load_result(tmp_path / "s.zarr"), load_result(tmp_path / "r.npz")
    assert isinstance(lazy, FrameStore)
    assert results.write_confident_ply(tmp_path / "a.ply", lazy) == results.write_confident_ply(tmp_path / "b.ply", loaded)
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
    assert np.array_equal(results.confident(lazy), results.confident(loaded))
    lazy._arrays = {k: Unread(a) for k, a in lazy._arrays.items()}  # what 'in', shape and the checks read of a store: no array
    assert "points" in lazy and "names" in lazy and "nothing" not in lazy and lazy.shape("points") == loaded["points"].shape
    results.check_result(lazy, "s.zarr")
    from test_viewer import free_port

    from avggt.viewer import serve

    said = io.StringIO()  # the viewer serves a store (read a frame at a time) as it serves its npz
    serve(load_result(tmp_path / "s.zarr"), port=free_port(), log=said).stop()
    assert "avggt view: http://127.0.0.1:" in said.getvalue()
    store = FrameStore.create(tmp_path / "partial.zarr")
    store.append({k: v for k, v in frames[0].items() if k != "camera_to_world"}, "0.png")
    with pytest.raises(ValueError, match="lacks camera_to_world"):
        load_result(tmp_path / "partial.zarr")


class Unread:
    """An array's shape, which fails when its values are read."""

    def __init__(self, array):
        self.shape, self.dtype = array.shape, array.dtype

    def __getitem__(self, index):
        raise AssertionError("an array was read")


WRITER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    from test_framestore import frame
    from avggt.framestore import FrameStore
    store = FrameStore.create({path!r}, flush_every={every})
    i = 0
    while True:
        store.append(frame(i, 30, 40), name=f"frame_{{i:05d}}.png")
        print(i, flush=True)
        i += 1
""")


@pytest.mark.slow
@pytest.mark.parametrize("every", [1, 3])
def test_a_writer_killed_mid_stream_leaves_its_committed_frames(tmp_path, every):
    """SIGKILL somewhere in the append loop: every committed frame reads back exactly, named,
    and at most ``every`` frames past the last one printed are lost."""
    import os

    for trial in (every,):
        path = tmp_path / f"s{trial}.zarr"
        code = WRITER.format(tests=os.path.dirname(__file__), path=str(path), every=every)
        writer = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        printed = -1
        while printed < 8 + 3 * trial:
            printed = int(writer.stdout.readline())
        time.sleep(0.011 * trial)  # land the kill somewhere else in an append
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        printed = max([printed, *(int(line) for line in writer.stdout.read().split())])
        writer.stdout.close()
        store = FrameStore.open(path)
        assert printed + 1 - every <= len(store) <= printed + 2, (len(store), printed)
        assert store.names == [f"frame_{i:05d}.png" for i in range(len(store))]
        for i, got in enumerate(store.iter_frames()):
            for k, v in frame(i, 30, 40).items():
                assert np.array_equal(got[k], v), (trial, i, k)
        assert len(load_result(path)["points"]) == len(store)
