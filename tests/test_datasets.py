"""Dataset readers on tiny folders written here, with known poses."""

import math
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from avggt.datasets import load_depth, load_scenes
from avggt.images import sample_frames


def c2w_for(i):
    a = math.radians(10 * i)
    P = np.eye(4)
    P[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    P[:3, 3] = [0.1 * i, -0.2 * i, 0.05 * i]
    return P


def quat_xyzw(R):
    """Quaternion (x, y, z, w) of a rotation matrix with positive trace."""
    w = math.sqrt(1 + np.trace(R)) / 2
    return [(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w), w]


def write_image(path, size=(64, 48)):
    Image.fromarray(np.full((size[1], size[0], 3), 128, np.uint8)).save(path)


def write_7scenes(folder, frames=5):
    seq = folder / "seq-01"
    seq.mkdir(parents=True)
    for i in range(frames):
        write_image(seq / f"frame-{i:06d}.color.png")
        np.savetxt(seq / f"frame-{i:06d}.pose.txt", c2w_for(i))
        depth = np.full((48, 64), 1500, np.uint16)
        depth[0, 0] = 65535
        Image.fromarray(depth).save(seq / f"frame-{i:06d}.depth.png")
    return folder


def test_7scenes_poses_depth_and_sampling(tmp_path):
    (scene,) = load_scenes(write_7scenes(tmp_path / "chess"), "7scenes", stride=2)
    assert [p.name for p in scene.images] == ["frame-000000.color.png", "frame-000002.color.png", "frame-000004.color.png"]
    torch.testing.assert_close(scene.c2w, torch.from_numpy(np.stack([c2w_for(i) for i in (0, 2, 4)])))
    assert scene.intrinsics[0, 0, 0] == 585 and scene.intrinsics[0, 1, 2] == 240
    depth = load_depth(scene.depths[0], scene.depth_scale)
    assert depth[0, 0] == 0 and depth[1, 1] == pytest.approx(1.5)


def test_tum_association_skips_frames_without_pose(tmp_path):
    (tmp_path / "rgb").mkdir()
    rgb_lines, gt_lines = ["# rgb"], ["# ground truth"]
    for i in range(4):
        write_image(tmp_path / "rgb" / f"{i}.png")
        rgb_lines.append(f"{100 + i:.4f} rgb/{i}.png")
    for i in (0, 1, 3):  # frame 2 has no pose within 0.02 s
        P = c2w_for(i)
        gt_lines.append(f"{100 + i + 0.01:.4f} " + " ".join(f"{v:.9f}" for v in [*P[:3, 3], *quat_xyzw(P[:3, :3])]))
    gt_lines.append("102.5000 9 9 9 0 0 0 1")
    (tmp_path / "rgb.txt").write_text("\n".join(rgb_lines))
    (tmp_path / "groundtruth.txt").write_text("\n".join(gt_lines))
    (scene,) = load_scenes(tmp_path, "tum")
    assert [p.name for p in scene.images] == ["0.png", "1.png", "3.png"]
    torch.testing.assert_close(scene.c2w, torch.from_numpy(np.stack([c2w_for(i) for i in (0, 1, 3)])), atol=1e-8, rtol=0)


def test_colmap_text_model_is_inverted_to_camera_to_world(tmp_path):
    sparse = tmp_path / "sparse" / "0"
    sparse.mkdir(parents=True)
    (tmp_path / "images").mkdir()
    (sparse / "cameras.txt").write_text("# cams\n1 PINHOLE 64 48 50 51 32 24\n2 SIMPLE_RADIAL 64 48 40 30 20 0.01\n")
    lines = ["# images"]
    for i in range(3):
        w2c = np.linalg.inv(c2w_for(i))
        x, y, z, w = quat_xyzw(w2c[:3, :3])
        lines += [f"{i + 1} {w} {x} {y} {z} {w2c[0, 3]} {w2c[1, 3]} {w2c[2, 3]} {1 + i % 2} img{i}.png", "10 20 -1"]
        write_image(tmp_path / "images" / f"img{i}.png")
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    (sparse / "points3D.txt").write_text("# points\n1 0.5 0.5 2 255 0 0 0.1 1 0\n2 1 1 3 0 255 0 0.1 2 0\n")
    (scene,) = load_scenes(tmp_path, "colmap")
    torch.testing.assert_close(scene.c2w, torch.from_numpy(np.stack([c2w_for(i) for i in range(3)])), atol=1e-8, rtol=0)
    assert scene.intrinsics[0].tolist() == [[50, 0, 32], [0, 51, 24], [0, 0, 1]]
    assert scene.intrinsics[1, 0, 0] == 40 and scene.points.shape == (2, 3)
    assert [p.name for p in scene.images] == ["img0.png", "img1.png", "img2.png"]


def test_plain_images_and_errors(tmp_path):
    for i in range(5):
        write_image(tmp_path / f"{i}.jpg")
    (scene,) = load_scenes(tmp_path, "images", max_frames=3)
    assert len(scene) == 3 and scene.c2w is None
    with pytest.raises(ValueError, match="format must be one of 7scenes, tum, colmap, images"):
        load_scenes(tmp_path, "scannet")
    with pytest.raises(FileNotFoundError, match="no 7-Scenes frames"):
        load_scenes(tmp_path, "7scenes")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_scenes(tmp_path / "nothing", "images")


def test_sample_frames_like_the_paper():
    assert len(sample_frames(1000, stride=3)) == 334 and len(sample_frames(1000, stride=3, max_frames=333)) == 333
    assert sample_frames(10, max_frames=4) == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="positive"):
        sample_frames(10, stride=0)


def write_pycolmap_model(folder, text):
    """A model written by pycolmap itself: two camera models, three posed images, two points."""
    import pycolmap

    model = pycolmap.Reconstruction()
    model.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=64, height=48, params=[50, 51, 32, 24], camera_id=1))
    model.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_RADIAL", width=64, height=48, params=[40, 30, 20, 0.01], camera_id=2))
    (folder / "images").mkdir(parents=True)
    for i in range(3):
        image = pycolmap.Image(name=f"img{i}.png", keypoints=np.array([[10.0, 20.0]]), camera_id=1 + i % 2, image_id=i + 1)
        model.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.linalg.inv(c2w_for(i))[:3]))
        write_image(folder / "images" / f"img{i}.png")
    for i, xyz in enumerate(([0.5, 0.5, 2.0], [1.0, 1.0, 3.0])):
        track = pycolmap.Track()
        track.add_element(i + 1, 0)
        model.add_point3D(np.array(xyz), track, np.array([255, 0, 0], np.uint8))
    sparse = folder / "sparse" / "0"
    sparse.mkdir(parents=True)
    (model.write_text if text else model.write_binary)(str(sparse))
    return sparse


def test_colmap_binary_and_text_models_read_alike(tmp_path):
    read = {}
    for text in (False, True):
        sparse = write_pycolmap_model(tmp_path / str(text), text)
        assert (sparse / ("images.txt" if text else "images.bin")).exists()
        (read[text],) = load_scenes(tmp_path / str(text), "colmap")
    for scene in read.values():
        torch.testing.assert_close(scene.c2w, torch.from_numpy(np.stack([c2w_for(i) for i in range(3)])), atol=1e-12, rtol=0)
        assert scene.intrinsics[0].tolist() == [[50, 0, 32], [0, 51, 24], [0, 0, 1]] and scene.intrinsics[1, 0, 0] == 40
        assert [p.name for p in scene.images] == ["img0.png", "img1.png", "img2.png"] and all(p.exists() for p in scene.images)
    np.testing.assert_array_equal(read[False].points, read[True].points)
    assert sorted(map(tuple, read[False].points)) == [(0.5, 0.5, 2.0), (1.0, 1.0, 3.0)]


def test_binary_colmap_without_pycolmap_names_the_extra(tmp_path, monkeypatch):
    write_pycolmap_model(tmp_path, text=False)
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # as if pycolmap were not installed
    with pytest.raises(ImportError, match=r"binary COLMAP model .* needs pycolmap: pip install 'avggt\[colmap\]'"):
        load_scenes(tmp_path, "colmap")
    with pytest.raises(FileNotFoundError, match="no COLMAP model"):
        load_scenes(tmp_path / "images", "colmap")
