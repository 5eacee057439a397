"""What ``avggt.images``, ``avggt.weights`` and ``avggt.inference`` make of a user's files: videos and sampling,
checkpoints (their family, their format), and each family's outputs in the common names."""

import sys

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import save_file

from avggt.geometry import quaternion_to_matrix
from avggt.inference import model_inputs, standardize
from avggt.adapters.registry import checkpoint_family
from avggt.images import find_images, iter_video, load_inputs
from avggt.weights import checkpoint_keys, load_state_dict
from avggt.testing import build


def write_video(path, frames=7, size=(96, 64)):
    """An mp4 whose frame ``i`` is flat grey ``30 i``."""
    av = pytest.importorskip("av")
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = *size, "yuv420p"
        for i in range(frames):
            image = np.full((size[1], size[0], 3), 30 * i, dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


@pytest.fixture()
def folder(tmp_path):
    for i in range(5):
        Image.new("RGB", (100, 60), (40 * i, 0, 0)).save(tmp_path / f"{i}.png")
    return tmp_path


def test_video_frames_are_sampled_every_n_up_to_max(tmp_path):
    video = write_video(tmp_path / "clip.mp4")
    frames = [image for _, image in iter_video(video, every=3)]
    assert [round(np.asarray(f).mean() / 30) for f in frames] == [0, 3, 6]
    assert len(list(iter_video(video, every=2, max_frames=2))) == 2
    images, names, available = load_inputs(video, width=70, every=2, max_frames=3)
    assert images.shape == (3, 3, 42, 70) and names == ["clip_000000.png", "clip_000002.png", "clip_000004.png"]
    assert available == 3
    np.testing.assert_allclose(images.mean(dim=(1, 2, 3)).numpy() * 255, [0, 60, 120], atol=6)


def test_a_broken_video_is_named(tmp_path):
    pytest.importorskip("av")
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video at all" * 10)
    with pytest.raises(ValueError, match="cannot read video .*bad.mp4"):
        list(iter_video(bad))


def test_folder_sampling_and_file_lists(folder):
    images, names, available = load_inputs(folder, width=70, every=2)
    assert names == ["0.png", "2.png", "4.png"] and available == 5
    np.testing.assert_allclose(images[:, 0].mean(dim=(1, 2)).numpy() * 255, [0, 80, 160], atol=1)
    _, names, _ = load_inputs([folder / "3.png", folder / "1.png"], width=70)
    assert names == ["3.png", "1.png"]  # a shell's list, in its order
    assert load_inputs(str(folder / "*.png"), width=70, max_frames=2)[1] == ["0.png", "1.png"]
    with pytest.raises(ValueError, match="--every|stride and max_frames must be positive"):
        load_inputs(folder, width=70, every=0)


def test_a_video_among_images_is_refused(folder):
    (folder / "clip.mp4").write_bytes(b"")
    with pytest.raises(ValueError, match="one video or images"):
        find_images([folder / "0.png", folder / "clip.mp4"])


@pytest.mark.parametrize("family", ["vggt", "pi3", "vggt_omega", "da3", "mapanything"])
def test_checkpoint_keys_name_their_family(tmp_path, family):
    state = build(family).state_dict()
    assert checkpoint_family(list(state)) == family
    assert checkpoint_family([f"model.{k}" for k in state]) == family  # the hub's wrapped DA3 layout
    save_file({f"model.{k}": v.clone() for k, v in state.items()}, tmp_path / "w.safetensors")
    assert set(load_state_dict(tmp_path / "w.safetensors")) == set(state)
    assert checkpoint_keys(tmp_path / "w.safetensors")[0].startswith("model.")


def test_pi3x_is_told_apart_by_its_metric_token():
    keys = list(build("pi3").state_dict())
    assert checkpoint_family(keys + ["metric_token"]) == "pi3x"
    assert checkpoint_family(["encoder.weight", "head.bias"]) is None


@pytest.mark.parametrize("content,message", [
    (b"\x00\x01junk" * 50, "is not a PyTorch checkpoint: it is neither the zip archive torch.save writes nor a pickle"),
    (None, "does not hold a state dict of tensors"),
])
def test_unreadable_checkpoints_are_explained(tmp_path, content, message):
    path = tmp_path / "w.pt"
    if content is None:
        torch.save([torch.zeros(2)], path)
    else:
        path.write_bytes(content)
    with pytest.raises(ValueError, match=message):
        load_state_dict(path)


def project(points, extrinsic, intrinsic):
    """Pixel coordinates and depth of world ``points [S, H, W, 3]`` in each frame's camera."""
    camera = points @ extrinsic[:, None, :3, :3].transpose(-1, -2) + extrinsic[:, None, None, :3, 3]
    uvw = camera @ intrinsic[:, None].transpose(-1, -2)
    return uvw[..., :2] / uvw[..., 2:], camera[..., 2]


def pose_enc(S, gen):
    quat = torch.nn.functional.normalize(torch.randn(S, 4, generator=gen, dtype=torch.float64), dim=-1)
    return torch.cat([torch.randn(S, 3, generator=gen, dtype=torch.float64), quat, torch.full((S, 2), 0.9, dtype=torch.float64)], -1)


@pytest.mark.parametrize("family", ["vggt_omega", "da3"])
def test_depth_families_get_points_that_project_back_to_their_pixels(family):
    gen = torch.Generator().manual_seed(0)
    S, H, W = 2, 5, 7
    depth = 1 + torch.rand(S, H, W, generator=gen, dtype=torch.float64)
    if family == "vggt_omega":
        raw = {"pose_enc": [pose_enc(S, gen)[None]], "depth": depth[None, ..., None], "depth_conf": torch.ones(1, S, H, W)}
    else:  # upstream DA3's world-to-camera extrinsics and intrinsics
        R = quaternion_to_matrix(torch.randn(S, 4, generator=gen, dtype=torch.float64))
        extrinsic = torch.cat([R, torch.randn(S, 3, 1, generator=gen, dtype=torch.float64)], -1)
        K = torch.tensor([[6.0, 0, 3.5], [0, 5.0, 2.5], [0, 0, 1]], dtype=torch.float64).expand(S, 3, 3)
        raw = {"depth": depth[None], "depth_conf": torch.ones(1, S, H, W), "extrinsics": extrinsic[None], "intrinsics": K[None]}
    out = standardize(family, raw, H, W)
    uv, z = project(out["points"].double(), out["extrinsic"].double(), out["intrinsic"].double())
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    torch.testing.assert_close(uv, torch.stack([u, v], -1).expand(S, H, W, 2), atol=1e-4, rtol=0)
    torch.testing.assert_close(z, depth, atol=1e-5, rtol=0)
    torch.testing.assert_close(out["camera_to_world"][:, :3].double() @ torch.cat([out["extrinsic"].double(), torch.tensor([[[0, 0, 0, 1.0]]]).expand(S, 1, 4).double()], 1),
                               torch.eye(4, dtype=torch.float64)[:3].expand(S, 3, 4), atol=1e-5, rtol=0)


def test_mapanything_views_become_one_scene_with_cameras():
    gen = torch.Generator().manual_seed(1)
    quats = torch.nn.functional.normalize(torch.randn(3, 4, generator=gen), dim=-1)
    views = [{"pts3d": torch.randn(1, 4, 6, 3, generator=gen), "conf": torch.rand(1, 4, 6, generator=gen),
              "cam_trans": torch.randn(1, 3, generator=gen), "cam_quats": quats[i : i + 1],
              "pts3d_cam": torch.randn(1, 4, 6, 3, generator=gen)} for i in range(3)]
    out = standardize("mapanything", views, 4, 6)
    torch.testing.assert_close(out["local_points"][0], views[0]["pts3d_cam"][0])
    torch.testing.assert_close(out["points"][1], views[1]["pts3d"][0])
    torch.testing.assert_close(out["camera_to_world"][2, :3, 3], views[2]["cam_trans"][0])
    torch.testing.assert_close(out["camera_to_world"][2, :3, :3], quaternion_to_matrix(quats[2]))
    torch.testing.assert_close(out["extrinsic"][2], torch.linalg.inv(out["camera_to_world"][2])[:3])


def test_mapanything_cameras_stay_on_the_device_of_its_points():
    """Its cameras are built where its outputs are ("meta" here, which refuses CPU operands
    as CUDA does), not on the CPU."""
    views = [{"pts3d": torch.empty(1, 4, 6, 3, device="meta"), "conf": torch.empty(1, 4, 6, device="meta"),
              "cam_trans": torch.empty(1, 3, device="meta"), "cam_quats": torch.empty(1, 4, device="meta")} for _ in range(2)]
    out = standardize("mapanything", views, 4, 6)
    assert {k: v.device.type for k, v in out.items()} == dict.fromkeys(("points", "conf", "camera_to_world", "extrinsic"), "meta")


def test_model_inputs_follow_each_family():
    images = torch.rand(3, 3, 28, 42)
    (vggt,) = model_inputs("vggt", images)
    assert torch.equal(vggt, images[None])
    (da3,) = model_inputs("da3", images)
    torch.testing.assert_close(da3[0, :, 1] * 0.224 + 0.456, images[:, 1])  # ImageNet-normalised
    (views,) = model_inputs("mapanything", images)
    assert len(views) == 3 and views[2]["data_norm_type"] == ["dinov2"]
    torch.testing.assert_close(views[2]["img"][0], da3[0, 2])


def test_random_vggt_omega_gets_upstreams_init_for_what_its_init_leaves_empty(tmp_path, monkeypatch):
    """Upstream VGGT-Omega's ``__init__`` leaves its layer scales and its key-bias masks to the
    checkpoint (``torch.empty``; the masks NaN), so ``--weights random`` applies upstream's own
    ``init_weights_vit``. Here a stand-in package in its place: its class leaves one layer
    scale NaN, and its init function fills it."""
    package = tmp_path / "vggt_omega" / "models"
    (package / "layers").mkdir(parents=True)
    (tmp_path / "vggt_omega" / "__init__.py").write_text("")
    (package / "__init__.py").write_text("from .vggt_omega import VGGTOmega\n")
    (package / "layers" / "__init__.py").write_text("")
    (package / "vggt_omega.py").write_text(
        "import math\nfrom avggt.testing import VGGTOmega as StandIn\n\n"
        "class VGGTOmega(StandIn):\n"
        "    def __init__(self):\n"
        "        super().__init__()\n"
        "        self.aggregator.frame_blocks[0].ls1.gamma.data.fill_(math.nan)\n")
    (package / "layers" / "vision_transformer.py").write_text(
        "from avggt.testing.layers import LayerScale\n\n"
        "def init_weights_vit(module, name=''):\n"
        "    if isinstance(module, LayerScale):\n"
        "        module.gamma.data.fill_(1e-5)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    from avggt.weights import build_model

    try:
        model, what = build_model("vggt_omega", "random")
    finally:  # later tests must not find this package as upstream's
        for name in [m for m in sys.modules if m.split(".")[0] == "vggt_omega"]:
            del sys.modules[name]
    assert what == "vggt_omega.models.vggt_omega.VGGTOmega with random weights"
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert model.aggregator.frame_blocks[0].ls1.gamma.eq(1e-5).all()


@pytest.fixture()
def da3_package(tmp_path, monkeypatch):
    """An installed Depth Anything 3 whose model module imports ``addict``, as upstream's does:
    a package on ``sys.path`` found in place of any real one (which comes back afterwards)."""
    model = tmp_path / "site" / "depth_anything_3" / "model"
    model.mkdir(parents=True)
    (model.parent / "__init__.py").write_text("")
    (model / "__init__.py").write_text("")
    (model / "da3.py").write_text("from addict import Dict\n\n\nclass DepthAnything3Net:\n    pass\n")
    for name in [m for m in sys.modules if m.split(".")[0] == "depth_anything_3"]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    yield monkeypatch
    for name in [m for m in sys.modules if m.split(".")[0] == "depth_anything_3"]:
        del sys.modules[name]  # the real package's modules, if any, are put back by monkeypatch


def test_random_weights_of_an_installed_package_missing_a_dependency_are_an_error_naming_it(da3_package, tmp_path, capsys):
    """``--weights random`` with upstream's code installed but ``addict`` missing: the error
    names ``addict`` (the cause), never the small stand-in built in its place; the planner
    follows the same rule. With ``addict`` there, the upstream class is what is built."""
    from avggt.cli import main
    from avggt.planning import planned_model
    from avggt.weights import build_model, model_class, random_stand_in_reason

    da3_package.setitem(sys.modules, "addict", None)  # import addict: ModuleNotFoundError, name 'addict'
    lacks = r"cannot import depth_anything_3.model.da3 for model 'da3': it imports 'addict', which is not installed"
    for attempt in (lambda: build_model("da3", "random"), lambda: random_stand_in_reason("da3"),
                    lambda: planned_model("da3", None)):
        with pytest.raises(ImportError, match=lacks):
            attempt()
    for i in range(2):
        Image.new("RGB", (56, 42), (90 * i, 0, 0)).save(tmp_path / f"{i}.png")
    rc = main(["run", "--model", "da3", "--weights", "random", "--images", str(tmp_path), "--width", "56",
               "--out", str(tmp_path / "r.npz"), "--quiet"])
    assert rc == 2 and not (tmp_path / "r.npz").exists()
    assert "it imports 'addict', which is not installed" in capsys.readouterr().err
    addict = type(sys)("addict")
    addict.Dict = dict
    da3_package.setitem(sys.modules, "addict", addict)
    assert random_stand_in_reason("da3") is None and model_class("da3").__module__ == "depth_anything_3.model.da3"


def test_random_weights_build_the_stand_in_only_where_upstream_is_not_installed_and_say_so(monkeypatch):
    from avggt.weights import build_model, random_stand_in_reason

    monkeypatch.setitem(sys.modules, "depth_anything_3", None)  # as if no such package were installed
    why = random_stand_in_reason("da3")
    assert why.startswith("cannot import depth_anything_3.model.da3: depth_anything_3 is not installed (pip install")
    model, what = build_model("da3", "random")
    assert type(model).__module__.startswith("avggt.testing") and what.endswith(why)


def corrupt_frame(video, index):
    """Overwrite the coded picture of frame ``index`` of ``video`` with bytes no decoder takes."""
    import av

    with av.open(str(video)) as container:
        pos, size = [(p.pos, p.size) for p in container.demux(video=0) if p.size][index]
    data = bytearray(video.read_bytes())
    data[pos:pos + size] = bytes(min(size, 4)) + b"\xff" * max(size - 4, 0)
    video.write_bytes(bytes(data))
    return video


def test_a_video_frame_that_does_not_decode_is_named_or_skipped(tmp_path):
    """Frame 3 of 7 garbled: read whole, the video is refused naming the frame; a stream stops
    at it (frames 0 to 2 given first), or with ``skip`` is told its name and goes on with frame
    4, every later frame keeping its name; a sampling that does not choose it never sees it."""
    from avggt.images import BadFrame, iter_inputs

    video = corrupt_frame(write_video(tmp_path / "clip.mp4", frames=7), 3)
    with pytest.raises(ValueError, match="cannot decode frame 3 of video .*clip.mp4"):
        list(iter_video(video))
    given = []
    with pytest.raises(BadFrame, match="frame clip_000003.png: cannot decode it") as stop:
        for image, name in iter_inputs(video, width=70):
            given.append((name, round(image.mean().item() * 255 / 30)))
    assert stop.value.name == "clip_000003.png" and given == [(f"clip_{i:06d}.png", i) for i in range(3)]
    skipped = []
    frames = iter_inputs(video, width=70, skip=lambda name, why: skipped.append((name, why)))
    given = [(name, round(image.mean().item() * 255 / 30)) for image, name in frames]
    assert given == [(f"clip_{i:06d}.png", i) for i in (0, 1, 2, 4, 5, 6)]
    assert [name for name, _ in skipped] == ["clip_000003.png"] and "Invalid data" in skipped[0][1]
    assert [name for _, name in iter_inputs(video, width=70, every=2)] == [f"clip_{i:06d}.png" for i in (0, 2, 4, 6)]
    chosen = iter_inputs(video, width=70, every=3)
    assert next(chosen)[1] == "clip_000000.png"
    with pytest.raises(BadFrame, match="frame clip_000003.png"):
        next(chosen)


def test_an_image_that_cannot_be_used_midway_is_named_or_skipped(folder):
    """A truncated image (its header whole, so no check up front sees it) stops a stream there,
    named, after the images before it, or is skipped; an image of another size is refused
    before the first frame, or with ``skip`` skipped, named with both sizes."""
    from avggt.images import BadFrame, iter_inputs

    data = (folder / "2.png").read_bytes()
    (folder / "2.png").write_bytes(data[: len(data) // 2])
    given = []
    with pytest.raises(BadFrame, match=r"frame 2.png: cannot read image .*2.png") as stop:
        for _, name in iter_inputs(folder, width=70):
            given.append(name)
    assert given == ["0.png", "1.png"] and stop.value.name == "2.png"
    skipped = []
    assert [n for _, n in iter_inputs(folder, width=70, skip=lambda *bad: skipped.append(bad))] == ["0.png", "1.png", "3.png", "4.png"]
    assert [name for name, _ in skipped] == ["2.png"]
    (folder / "2.png").write_bytes(data)
    Image.new("RGB", (80, 60)).save(folder / "3.png")
    with pytest.raises(ValueError, match="images must all have one size"):
        next(iter_inputs(folder, width=70))
    skipped.clear()
    assert [n for _, n in iter_inputs(folder, width=70, skip=lambda *bad: skipped.append(bad))] == ["0.png", "1.png", "2.png", "4.png"]
    assert skipped == [("3.png", "it is 80x60, the stream's frames are 100x60")]
