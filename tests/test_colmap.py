"""COLMAP export: read back with pycolmap (an independent reader) and checked by projection."""

import re
import sys

import numpy as np
import pycolmap
import pytest
import torch

from avggt.colmap import write_colmap
from avggt.datasets import load_scenes
from avggt.geometry import intrinsics_from_local_points, quaternion_to_matrix

S, H, W = 3, 12, 16


def consistent_result(seed=0, family="vggt"):
    """A run whose world points are the unprojected depths of known cameras (VGGT's pixel
    convention: pixel (v, u) at image coordinate (u, v), principal point at the centre)."""
    gen = torch.Generator().manual_seed(seed)
    K = torch.tensor([[[20.0 + 3 * i, 0, W / 2], [0, 22.0 + 2 * i, H / 2], [0, 0, 1]] for i in range(S)], dtype=torch.float64)
    R = quaternion_to_matrix(torch.randn(S, 4, generator=gen, dtype=torch.float64))
    t = torch.randn(S, 3, generator=gen, dtype=torch.float64)
    w2c = torch.cat([R, t[..., None]], -1)
    depth = 1 + torch.rand(S, H, W, generator=gen, dtype=torch.float64)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    x = (u - K[:, None, None, 0, 2]) / K[:, None, None, 0, 0] * depth
    y = (v - K[:, None, None, 1, 2]) / K[:, None, None, 1, 1] * depth
    local = torch.stack([x, y, depth], -1)
    world = torch.einsum("sij,shwj->shwi", R.transpose(1, 2), local - t[:, None, None])
    c2w = torch.eye(4, dtype=torch.float64).repeat(S, 1, 1)
    c2w[:, :3, :3], c2w[:, :3, 3] = R.transpose(1, 2), torch.einsum("sij,sj->si", R.transpose(1, 2), -t)
    result = {"extrinsic": w2c.numpy(), "camera_to_world": c2w.numpy(), "points": world.numpy(),
              "conf": torch.rand(S, H, W, generator=gen).numpy(), "images": torch.rand(S, 3, H, W, generator=gen).numpy()}
    if family == "vggt":
        result["intrinsic"] = K.numpy()
    else:
        result["local_points"] = local.numpy()
    return result, K.numpy()


def read(folder):
    model = pycolmap.Reconstruction()
    model.read(str(folder / "sparse" / "0"))
    return model


@pytest.mark.parametrize("family", ["vggt", "pi3"])
def test_export_reads_back_with_the_cameras_poses_and_points(tmp_path, family):
    result, K = consistent_result(family=family)
    counts = write_colmap(result, tmp_path, image_names=["a.png", "b.png", "c.png"])
    model = read(tmp_path)
    keep = result["conf"] >= np.median(result["conf"])
    assert counts == {"cameras": 3, "images": 3, "points": int(keep.sum())} and model.num_points3D() == keep.sum()

    for i, name in enumerate(["a.png", "b.png", "c.png"]):
        image = model.find_image_with_name(name)
        assert (tmp_path / "images" / name).exists()
        np.testing.assert_allclose(image.cam_from_world().matrix(), result["extrinsic"][i], atol=1e-12)
        camera = model.cameras[image.camera_id]
        assert camera.model.name == "PINHOLE" and (camera.width, camera.height) == (W, H)
        # COLMAP's pixel centres are at +0.5: the principal point moves by half a pixel.
        np.testing.assert_allclose(camera.params, [K[i, 0, 0], K[i, 1, 1], K[i, 0, 2] + 0.5, K[i, 1, 2] + 0.5], rtol=1e-9)

    want = {tuple(p): tuple(c) for p, c in zip(result["points"][keep], (result["images"].transpose(0, 2, 3, 1)[keep] * 255).round())}
    for point in model.points3D.values():
        assert tuple(point.color) == want[tuple(point.xyz)]
        (element,) = point.track.elements
        image = model.images[element.image_id]
        observed = image.points2D[element.point2D_idx].xy
        # world-to-camera pose, then the camera: the point lands on the centre of its pixel
        projected = model.cameras[image.camera_id].img_from_cam(image.cam_from_world() * point.xyz)
        np.testing.assert_allclose(projected, observed, atol=1e-6)
        assert observed[0] % 1 == 0.5 and observed[1] % 1 == 0.5


def test_our_readers_read_the_export_in_both_formats(tmp_path):
    result, K = consistent_result(seed=1)
    scenes = {}
    for text in (False, True):
        write_colmap(result, tmp_path / str(text), text=text)
        (scenes[text],) = load_scenes(tmp_path / str(text), "colmap")
    for scene in scenes.values():
        np.testing.assert_allclose(scene.c2w.numpy(), result["camera_to_world"], atol=1e-9)
        np.testing.assert_allclose(scene.intrinsics[:, 0, 2].numpy(), K[:, 0, 2] + 0.5)
        assert [p.name for p in scene.images] == ["frame_0000.png", "frame_0001.png", "frame_0002.png"]
    np.testing.assert_allclose(scenes[False].points, scenes[True].points, rtol=1e-12)


def test_pi3_intrinsics_are_fitted_to_its_local_points():
    result, K = consistent_result(seed=2, family="pi3")
    fitted = intrinsics_from_local_points(torch.from_numpy(result["local_points"]))
    np.testing.assert_allclose(fitted.numpy(), K, rtol=1e-12)
    noisy = result["local_points"] * np.array([1.1, 1.0, 1.0])  # points 10% wider: a 10% shorter fx
    assert intrinsics_from_local_points(torch.from_numpy(noisy))[0, 0, 0].item() == pytest.approx(K[0, 0, 0] / 1.1)


def test_export_limits_points_and_refuses_what_colmap_cannot_hold(tmp_path, monkeypatch):
    result, _ = consistent_result(seed=3)
    assert write_colmap(result, tmp_path / "few", max_points=50)["points"] == 50 and read(tmp_path / "few").num_points3D() == 50
    bad = dict(result, intrinsic=result["intrinsic"] * np.array([-1.0, 1, 1])[:, None])
    with pytest.raises(ValueError, match="3 of 3 frames have unusable focal lengths"):
        write_colmap(bad, tmp_path / "bad")
    with pytest.raises(ValueError, match="image_names must be 3 distinct names"):
        write_colmap(result, tmp_path / "names", image_names=["a.png", "a.png", "b.png"])
    monkeypatch.setitem(sys.modules, "pycolmap", None)
    with pytest.raises(ImportError, match=r"pip install 'avggt\[colmap\]'"):
        write_colmap(result, tmp_path / "none")


@pytest.mark.parametrize("escape", ["../outside.png", "sub/../../outside.png", "ABSOLUTE", ""])
def test_image_names_must_stay_inside_the_images_folder(tmp_path, escape):
    result, _ = consistent_result(seed=4)
    escape = str(tmp_path / "outside.png") if escape == "ABSOLUTE" else escape
    with pytest.raises(ValueError, match=rf"image_names must be relative paths inside the model's images/ folder .*got {re.escape(repr(escape))}"):
        write_colmap(result, tmp_path / "out", image_names=["a.png", escape, "b.png"])
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == []  # nothing written, inside or out


def test_image_names_may_name_subfolders_of_the_images_folder(tmp_path):
    result, _ = consistent_result(seed=4)
    write_colmap(result, tmp_path, image_names=["a.png", "left/b.png", "left/c.png"])
    assert sorted(p.relative_to(tmp_path / "images").as_posix() for p in (tmp_path / "images").rglob("*.png")) == [
        "a.png", "left/b.png", "left/c.png"]
    assert sorted(image.name for image in read(tmp_path).images.values()) == ["a.png", "left/b.png", "left/c.png"]


def test_an_interrupted_export_leaves_the_earlier_model(tmp_path, monkeypatch):
    """The model is written beside the folder and swapped in whole: a failure midway (the disk
    full while the second image is saved) leaves the earlier model as it was, and nothing else."""
    from PIL import Image

    result, _ = consistent_result(seed=1)
    folder = tmp_path / "model"
    write_colmap(result, folder)
    before = {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}
    saved = []
    original = Image.Image.save

    def save(self, path, *args, **kwargs):
        if saved:
            raise OSError(28, "No space left on device")
        saved.append(path)
        return original(self, path, *args, **kwargs)

    monkeypatch.setattr(Image.Image, "save", save)
    with pytest.raises(OSError, match=f"could not write {re.escape(str(folder))}: \\[Errno 28\\] No space left on device"):
        write_colmap(consistent_result(seed=2)[0], folder)
    assert {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["model"]
    monkeypatch.undo()
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds more than a COLMAP model \\(notes.txt\\)"):
        write_colmap(result, folder)
