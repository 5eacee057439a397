"""``avggt run --stream`` on inputs that go wrong midway (``--bad-frames``), and the flags only a
stream takes."""

import numpy as np
import pytest
from PIL import Image

from avggt.cli import main
from avggt.framestore import load_result


def images(folder, count):
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(count):
        Image.fromarray((rng.random((42, 70, 3)) * 255).astype("uint8")).save(folder / f"{i}.png")
    return folder


def stream(tmp_path, folder, out, *flags):
    return main(["run", "--stream", "--model", "streamvggt", "--weights", "random", "--images", str(folder), "--width", "70",
                 "--out", str(tmp_path / out), *flags])


def truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # the header whole: only decoding it fails


def test_a_bad_frame_midway_stops_the_stream_with_the_frames_before_it_or_is_skipped(tmp_path, capsys):
    """Frame 3 of 6 truncated. ``stop`` (the default): exit 1 naming it, the store and the npz
    hold frames 0 to 2 exactly as a clean stream's. ``skip``: a warning naming it, even with
    ``--quiet``, and the five others, bit for bit what a stream of those five alone gives (the
    bad frame left no trace in the session)."""
    folder = images(tmp_path / "images", 6)
    clean = images(tmp_path / "clean", 6)
    (clean / "3.png").unlink()
    assert stream(tmp_path, clean, "clean.npz", "--quiet") == 0
    want = np.load(tmp_path / "clean.npz")
    truncate(folder / "3.png")

    assert stream(tmp_path, folder, "stop.npz") == 1
    err = capsys.readouterr().err
    assert "the stream stopped at frame 3.png: cannot read image" in err and "the outputs hold the 3 frames before it" in err
    assert "--bad-frames skip" in err
    stopped, store = np.load(tmp_path / "stop.npz"), load_result(tmp_path / "stop.zarr")
    assert list(stopped["names"]) == store.names == ["0.png", "1.png", "2.png"]
    for key in ("depth", "points", "conf", "extrinsic", "images"):
        np.testing.assert_array_equal(stopped[key], want[key][:3])
        np.testing.assert_array_equal(store[key], want[key][:3])

    assert stream(tmp_path, folder, "skip.npz", "--bad-frames", "skip", "--quiet") == 0
    out, err = capsys.readouterr()
    assert err.count("warning: skipped frame 3.png: cannot read image") == 1 and "1 skipped: 3.png" in out
    skipped = np.load(tmp_path / "skip.npz")
    assert list(skipped["names"]) == list(want["names"]) == ["0.png", "1.png", "2.png", "4.png", "5.png"]
    for key in ("depth", "points", "conf", "depth_conf", "extrinsic", "intrinsic", "images"):
        np.testing.assert_array_equal(skipped[key], want[key])


def test_a_first_frame_that_cannot_be_read_or_all_of_them_say_so_before_the_model_loads(tmp_path, capsys):
    folder = images(tmp_path / "images", 2)
    truncate(folder / "0.png")
    assert stream(tmp_path, folder, "r.npz") == 2
    err = capsys.readouterr().err
    assert "frame 0.png: cannot read image" in err and "nothing was streamed (--bad-frames skip streams past such frames)" in err
    assert "loading" not in err
    truncate(folder / "1.png")
    assert stream(tmp_path, folder, "r.npz", "--bad-frames", "skip") == 2
    err = capsys.readouterr().err
    assert "no frames to stream (all 2 frames were skipped)" in err and err.count("warning: skipped frame") == 2
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "r.zarr").exists()


@pytest.mark.parametrize("flags, shown", [(["--bad-frames", "skip"], "--bad-frames skip"), (["--view"], "--view"),
                                          (["--store", "s.zarr"], "--store s.zarr"), (["--stream-mode", "window"], "--stream-mode window")])
def test_the_flags_of_a_stream_are_refused_by_name_without_stream(tmp_path, capsys, flags, shown):
    folder = images(tmp_path / "images", 1)
    assert main(["run", "--model", "streamvggt", "--weights", "random", "--images", str(folder), "--width", "70",
                 "--out", str(tmp_path / "r.npz"), *flags]) == 2
    assert f"{shown} is for a stream: add --stream" in capsys.readouterr().err
    assert not (tmp_path / "r.npz").exists()


def test_a_streams_colmap_ply_glb_and_preview_are_read_from_its_store(tmp_path, capsys):
    """``run --stream --colmap`` (refused before the store read a frame at a time) and the other
    outputs beside it: the COLMAP model the npz would give, its images named as the inputs."""
    pycolmap = pytest.importorskip("pycolmap")
    import torch
    from safetensors.torch import save_file

    from avggt.colmap import write_colmap
    from avggt.testing import build

    torch.manual_seed(0)
    model = build("streamvggt")
    with torch.no_grad():  # random weights give negative focals, which no COLMAP camera holds
        model.camera_head.pose_branch.weight[7:9] = 0
        model.camera_head.pose_branch.bias[7:9] = 0.25
    save_file(model.state_dict(), str(tmp_path / "w.safetensors"))
    folder = images(tmp_path / "images", 3)
    outs = {"colmap": tmp_path / "colmap", "ply": tmp_path / "p.ply", "glb": tmp_path / "s.glb", "preview": tmp_path / "p.png"}
    assert main(["run", "--stream", "--model", "streamvggt", "--weights", str(tmp_path / "w.safetensors"), "--model-class",
                 "avggt.testing.streamvggt:StreamVGGT", "--images", str(folder), "--width", "70", "--quiet",
                 "--out", str(tmp_path / "r.npz"), *[f for k, v in outs.items() for f in (f"--{k}", str(v))]]) == 0
    said = capsys.readouterr().out
    assert all(f" {path}" in said for path in outs.values()), said
    npz = dict(np.load(tmp_path / "r.npz"))
    write_colmap(npz, tmp_path / "from_npz", image_names=list(npz["names"]))
    for part in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (outs["colmap"] / "sparse" / "0" / part).read_bytes() == (tmp_path / "from_npz" / "sparse" / "0" / part).read_bytes()
    read = pycolmap.Reconstruction()
    read.read(str(outs["colmap"] / "sparse" / "0"))
    assert sorted(i.name for i in read.images.values()) == ["0.png", "1.png", "2.png"] and read.num_points3D() > 0
    assert sorted(p.name for p in (outs["colmap"] / "images").iterdir()) == ["0.png", "1.png", "2.png"]
