"""Result files: every writer atomic (an interrupted write leaves the earlier file as it was, no
temporary file behind, the path named), the npz written from pieces read as ``np.savez_compressed``
wrote it, and the PLY of the confident points found a frame at a time equal to the whole-array one."""

import errno
import os
import subprocess
import uuid

import numpy as np
import pytest

from avggt import results


def scene(rng, frames=4, height=7, width=9, ties=False):
    conf = rng.random((frames, height, width)).astype(np.float32)
    if ties:
        conf = np.round(conf * 4).astype(np.float32) / 4
    conf[0, 1, 2] = np.nan
    points = rng.normal(size=(frames, height, width, 3)).astype(np.float32)
    points[-1, 0, 0, 1] = np.inf
    return {"points": points, "conf": conf, "images": rng.random((frames, 3, height, width)).astype(np.float32),
            "extrinsic": rng.normal(size=(frames, 3, 4)).astype(np.float32),
            "camera_to_world": rng.normal(size=(frames, 4, 4)).astype(np.float32),
            "intrinsic": rng.normal(size=(frames, 3, 3)).astype(np.float32),
            "names": np.array([f"frame {i}.png" for i in range(frames)]), "settings": np.array('{"model": "x"}')}


PER_PIXEL = ("points", "conf", "images", "depth", "local_points")  # what a long stream cannot hold whole


class Frames(dict):
    """A result that hands out one frame at a time (as a frame store does) and fails if anything
    reads a per-pixel array whole; the cameras and names, a few numbers a frame, read whole."""

    def __init__(self, arrays):
        super().__init__(arrays)
        self.reads = 0

    def iter_frames(self, keys):
        for i in range(len(dict.__getitem__(self, "conf"))):
            self.reads += 1
            yield {k: dict.__getitem__(self, k)[i].copy() for k in keys}

    def shape(self, key):
        return dict.__getitem__(self, key).shape

    def __getitem__(self, key):
        if key in PER_PIXEL:
            raise AssertionError(f"{key} read whole")
        return dict.__getitem__(self, key)


@pytest.mark.parametrize("quantile", [0.0, 0.3, 0.5, 0.77, 1.0])
@pytest.mark.parametrize("ties", [False, True])
def test_confident_ply_frame_by_frame_equals_the_whole_arrays(tmp_path, quantile, ties):
    rng = np.random.default_rng(int(quantile * 100) + ties)
    arrays = scene(rng, frames=5, height=11, width=6, ties=ties)
    arrays["conf"][2] -= 0.5  # negative confidences too: the radix select's sign flip
    keep = results.confident(arrays, quantile)
    results.write_ply(tmp_path / "whole.ply", arrays["points"][keep], results.colors(arrays)[keep])
    lazy = Frames(arrays)
    said = results.write_confident_ply(tmp_path / "frames.ply", lazy, quantile)
    assert (tmp_path / "frames.ply").read_bytes() == (tmp_path / "whole.ply").read_bytes()
    finite = np.isfinite(arrays["points"]).all(-1) & np.isfinite(arrays["conf"])
    constant = bool(np.ptp(arrays["conf"][finite]) == 0)
    assert said == results.kept_words(int(keep.sum()), int(finite.sum()), constant)
    assert lazy.reads == 4 * 5  # a frame at a time: the count pass, two radix passes, the writing pass


@pytest.mark.parametrize("quantile, max_points", [(0.5, None), (0.5, 17), (0.9, 5), (None, None), (None, 40), (0.5, 10_000)])
def test_sampled_points_read_a_frame_at_a_time_are_the_whole_arrays_choice(quantile, max_points):
    """The points :func:`sample_points` reads a frame at a time are those of the whole arrays:
    the confident (or, with no quantile, the finite) pixels in frame order, and the seeded
    subset is ``default_rng(seed).choice`` of their ``np.nonzero`` indices, sorted."""
    rng = np.random.default_rng(3)
    arrays = scene(rng, frames=5, height=7, width=9)
    arrays["points"][2] = np.nan  # a frame with no finite point
    finite = np.isfinite(arrays["points"]).all(-1) & np.isfinite(arrays["conf"])
    keep = finite if quantile is None else finite & (arrays["conf"] >= np.quantile(arrays["conf"][finite], quantile))
    where = np.nonzero(keep)
    if max_points is not None and len(where[0]) > max_points:
        pick = np.sort(np.random.default_rng(11).choice(len(where[0]), max_points, replace=False))
        where = tuple(axis[pick] for axis in where)
    sample = results.sample_points(Frames(arrays), quantile, max_points, seed=11)
    for got, want in zip((sample.frame, sample.row, sample.col), where):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(sample.points, arrays["points"][where])
    np.testing.assert_array_equal(sample.conf, arrays["conf"][where])
    np.testing.assert_array_equal(sample.rgb, arrays["images"].transpose(0, 2, 3, 1)[where])
    assert sample.kept == int(keep.sum()) and sample.finite == int(finite.sum())
    with pytest.raises(ValueError, match="max_points must be positive"):
        results.sample_points(arrays, quantile, 0)


def test_the_views_of_a_result_read_it_a_frame_at_a_time(tmp_path):
    """COLMAP, the glb and the preview written from a result that only gives one frame at a
    time (as a long stream's store is read) are the files the whole arrays give, byte for byte."""
    pytest.importorskip("pycolmap")
    from avggt.colmap import write_colmap
    from avggt.glb import write_glb
    from avggt.preview import save_preview

    arrays = scene(np.random.default_rng(5), frames=4, height=14, width=21)
    arrays["intrinsic"] = np.tile(np.array([[20, 0, 10], [0, 20, 7], [0, 0, 1]], np.float32), (4, 1, 1))
    names = [f"{i}.png" for i in range(4)]
    finite = np.isfinite(arrays["points"]).all(-1) & np.isfinite(arrays["conf"])
    kept = int((arrays["conf"][finite] >= np.median(arrays["conf"][finite])).sum())
    for source, lazy in (("whole", arrays), ("frames", Frames(arrays))):
        (tmp_path / source).mkdir()
        write_colmap(lazy, tmp_path / source / "colmap", image_names=names, max_points=50)
        assert write_glb(tmp_path / source / "scene.glb", lazy)["kept"].startswith(f"{kept:,} of {int(finite.sum()):,} points")
        save_preview(lazy, tmp_path / source / "preview.png", max_points=60)
    for path in sorted((tmp_path / "whole").rglob("*")):
        if path.is_file():
            assert path.read_bytes() == (tmp_path / "frames" / path.relative_to(tmp_path / "whole")).read_bytes(), path


def test_a_cut_found_once_serves_every_view_in_a_pass_each(tmp_path):
    """The confidence rule found once (three passes) and given to the PLY and to the points
    sampled with and without a limit: one pass each (two with a limit, to count), the same
    files and points as each finding it itself."""
    arrays = scene(np.random.default_rng(9), frames=5, height=7, width=9)
    lazy = Frames(arrays)
    cut = results.confidence_cut(lazy)
    assert lazy.reads == 3 * 5
    assert results.write_confident_ply(tmp_path / "cut.ply", lazy, cut) == results.write_confident_ply(tmp_path / "own.ply", arrays)
    assert (tmp_path / "cut.ply").read_bytes() == (tmp_path / "own.ply").read_bytes() and lazy.reads == 4 * 5
    for max_points, passes in ((None, 1), (20, 2)):
        before = lazy.reads
        got, want = results.sample_points(lazy, cut, max_points), results.sample_points(arrays, 0.5, max_points)
        assert lazy.reads - before == passes * 5
        for field in ("frame", "row", "col", "points", "conf", "rgb", "kept", "finite", "constant"):
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field))


def test_threshold_is_numpys_quantile_on_random_data():
    rng = np.random.default_rng(7)
    for trial in range(200):
        n = int(rng.integers(1, 400))
        conf = (rng.standard_normal(n) * 10 ** rng.uniform(-30, 30)).astype(np.float32)
        if trial % 3 == 0:
            conf = np.round(conf)  # many ties, zeros of both signs
        q = float(rng.random()) if trial % 5 else float(rng.integers(0, 2))
        arrays = {"conf": conf.reshape(1, 1, n), "points": np.zeros((1, 1, n, 3), np.float32)}
        threshold, count, constant = results._threshold(arrays, q)
        expected = np.quantile(conf, q)
        assert count == n and constant == (conf.min() == conf.max())
        assert threshold == expected and np.asarray(threshold).dtype == expected.dtype, (trial, threshold, expected)


def test_npz_from_pieces_reads_as_savez_compressed(tmp_path):
    arrays = scene(np.random.default_rng(1))
    results.write_npz(tmp_path / "whole.npz", arrays)
    members = [(k, v.dtype, v.shape, list(v) if v.ndim else [v]) for k, v in arrays.items()]
    results.write_npz_members(tmp_path / "pieces.npz", members)
    with np.load(tmp_path / "whole.npz") as whole, np.load(tmp_path / "pieces.npz") as pieces:
        assert sorted(whole.files) == sorted(pieces.files) == sorted(arrays)
        for k in arrays:
            assert pieces[k].dtype == whole[k].dtype and pieces[k].shape == whole[k].shape
            assert pieces[k].tobytes() == whole[k].tobytes(), k
    with pytest.raises(ValueError, match="'conf': pieces gave 63 values"):
        results.write_npz_members(tmp_path / "short.npz", [("conf", np.float32, (2, 7, 9), [arrays["conf"][0]])])
    assert not (tmp_path / "short.npz").exists() and sorted(os.listdir(tmp_path)) == ["pieces.npz", "whole.npz"]


def full_disk(after):
    """A write that fails with ENOSPC once ``after`` bytes went through it."""
    state = {"left": after}

    def write(original):
        def failing(self, data):
            n = len(memoryview(data).cast("B"))
            if n > state["left"]:
                original(self, bytes(memoryview(data).cast("B")[: state["left"]]))
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            state["left"] -= n
            return original(self, data)
        return failing
    return write


@pytest.mark.parametrize("writer", ["npz", "ply"])
def test_an_interrupted_write_leaves_the_earlier_file(tmp_path, monkeypatch, writer):
    arrays = scene(np.random.default_rng(2), frames=6, height=20, width=30)
    target = tmp_path / f"r.{writer}"
    earlier = b"the earlier result"
    target.write_bytes(earlier)
    if writer == "npz":
        import zipfile

        monkeypatch.setattr(zipfile._ZipWriteFile, "write", full_disk(3000)(zipfile._ZipWriteFile.write))
        write = lambda: results.write_npz(target, arrays)  # noqa: E731
    else:
        def copy(src, dst):  # the records copied after the header: some of them, then the disk is full
            dst.write(src.read(200))
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        monkeypatch.setattr(results.shutil, "copyfileobj", copy)
        write = lambda: results.write_confident_ply(target, arrays)  # noqa: E731
    with pytest.raises(OSError, match=rf"could not write {target}: \[Errno 28\] No space left on device$"):
        write()
    assert target.read_bytes() == earlier
    assert os.listdir(tmp_path) == [target.name], "a temporary file was left behind"


def test_atomic_folder_replaces_the_earlier_folder_only_when_complete(tmp_path):
    folder = tmp_path / "model"
    folder.mkdir()
    (folder / "old.txt").write_text("earlier")
    with pytest.raises(RuntimeError, match="midway"):
        with results.atomic_output(folder, folder=True) as tmp:
            (tmp / "new.txt").write_text("half")
            raise RuntimeError("midway")
    assert [p.name for p in folder.iterdir()] == ["old.txt"] and os.listdir(tmp_path) == ["model"]
    with results.atomic_output(folder, folder=True) as tmp:
        (tmp / "sub").mkdir()
        (tmp / "sub" / "new.txt").write_text("whole")
    assert sorted(str(p.relative_to(folder)) for p in folder.rglob("*")) == ["sub", "sub/new.txt"]
    assert os.listdir(tmp_path) == ["model"]


@pytest.fixture()
def small_disk(tmp_path):
    """A 1 MB tmpfs (root only): a real full disk."""
    mount = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], capture_output=True, text=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or done.returncode}): the monkeypatched tests cover it")
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


def test_a_full_disk_keeps_the_earlier_npz_and_names_it(small_disk):
    target = small_disk / "r.npz"
    small = scene(np.random.default_rng(3), frames=2)
    results.write_npz(target, small)
    before = target.read_bytes()
    noise = np.random.default_rng(4).random((4, 3, 200, 200)).astype(np.float32)  # 1.9 MB that does not compress
    with pytest.raises(OSError, match=rf"could not write {target}: \[Errno 28\] No space left on device$"):
        results.write_npz(target, {**small, "images": noise})
    assert target.read_bytes() == before and os.listdir(small_disk) == ["r.npz"]
    with np.load(target) as data:
        assert np.array_equal(data["conf"], small["conf"], equal_nan=True)
