"""``avggt run`` end to end on stand-in models and checkpoints written here; ``avggt demo`` in small."""

import argparse
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file, save_file

import avggt
from avggt.cli import main
from avggt.demo import run_demo
from avggt.inference import predict
from avggt.io import load_images
from avggt.testing import build


@pytest.fixture()
def scene(tmp_path):
    rng = np.random.default_rng(0)
    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(3):
        Image.fromarray((rng.random((100, 150, 3)) * 255).astype("uint8")).save(folder / f"frame_{i}.png")
    torch.manual_seed(0)
    save_file(build("vggt").state_dict(), tmp_path / "vggt.safetensors")
    torch.manual_seed(1)
    torch.save(build("pi3").state_dict(), tmp_path / "pi3.pt")
    return tmp_path


def run_cli(*args):
    return main([str(a) for a in args])


def test_run_vggt_writes_what_the_patched_model_predicts(scene, capsys):
    out, ply = scene / "r.npz", scene / "p.ply"
    rc = run_cli("run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", scene / "vggt.safetensors",
                 "--images", scene / "images", "--width", 70, "--out", out, "--ply", ply, "--compare", "--sigma", 2)
    assert rc == 0
    saved = np.load(out)
    assert saved["depth"].shape == (3, 42, 70) and saved["points"].shape == (3, 42, 70, 3)
    assert saved["extrinsic"].shape == (3, 3, 4) and saved["intrinsic"].shape == (3, 3, 3)

    torch.manual_seed(0)
    model = build("vggt")
    model.load_state_dict(load_file(scene / "vggt.safetensors"))
    avggt.patch_model(model, sigma=2)
    images = load_images(sorted((scene / "images").iterdir()), width=70)
    want = predict(model, "vggt", images)
    np.testing.assert_allclose(saved["depth"], want["depth"].numpy(), rtol=1e-5)
    np.testing.assert_allclose(saved["extrinsic"], want["extrinsic"].numpy(), rtol=1e-5, atol=1e-6)

    header = ply.read_bytes().split(b"end_header\n")[0].decode()
    count = int(header.split("element vertex ")[1].split()[0])
    assert 0 < count <= 3 * 42 * 70 and len(ply.read_bytes()) == len(header) + len("end_header\n") + 15 * count
    printed = capsys.readouterr().out
    assert "speedup" in printed and "| depth |" in printed


def test_run_pi3_from_a_pt_checkpoint_and_a_glob(scene):
    out = scene / "pi3.npz"
    rc = run_cli("run", "--model", "pi3", "--model-class", "avggt.testing:Pi3", "--weights", scene / "pi3.pt",
                 "--images", scene / "images" / "*.png", "--width", 70, "--out", out, "--config", "pi3_sigma9")
    assert rc == 0
    saved = np.load(out)
    assert saved["points"].shape == (3, 42, 70, 3) and saved["camera_to_world"].shape == (3, 4, 4)


@pytest.mark.parametrize("case,message", [
    ("no_images", "no images"),
    ("bad_image", "cannot read image"),
    ("mixed_sizes", "images must all have one size; got 2 sizes"),
    ("wrong_weights", "do not fit VGGT"),
    ("missing_weights", "does not exist"),
    ("pickle", "not a plain-tensor checkpoint"),
    ("no_package", "cannot import vggt.models.vggt"),
    ("bad_width", "width must be a multiple of 14"),
])
def test_run_errors_are_clear(scene, capsys, case, message):
    images, weights, extra = scene / "images", scene / "vggt.safetensors", []
    model_class = ["--model-class", "avggt.testing:VGGT"]
    if case == "no_images":
        images = scene / "nowhere"
    elif case == "bad_image":
        (images / "zz.png").write_bytes(b"not a png")
    elif case == "mixed_sizes":
        Image.new("RGB", (80, 60)).save(images / "small.png")
    elif case == "wrong_weights":
        weights = scene / "pi3.pt"
    elif case == "missing_weights":
        weights = scene / "nothing.safetensors"
    elif case == "pickle":
        weights = scene / "evil.pt"
        torch.save({"model": {"w": torch.zeros(1)}, "extra": argparse.Namespace(run="code")}, weights)
    elif case == "no_package":
        model_class = []
    elif case == "bad_width":
        extra = ["--width", 75]
    rc = run_cli("run", "--model", "vggt", *model_class, "--weights", weights, "--images", images, "--width", 70, *extra)
    assert rc == 2
    assert message in capsys.readouterr().err


def test_unknown_model_name_is_refused(scene):
    with pytest.raises(SystemExit):
        run_cli("run", "--model", "dust3r", "--weights", scene / "vggt.safetensors", "--images", scene / "images")


def test_python_dash_m_works():
    done = subprocess.run([sys.executable, "-m", "avggt", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "demo" in done.stdout and "run" in done.stdout


def test_demo_rows_in_small():
    rows = run_demo(frames=(2,), size=28, sigmas=(4, 9), repeats=1, progress=False)
    assert [r["method"] for r in rows] == ["original", "AVGGT(4)", "AVGGT(9)"]
    base, *patched = rows
    assert base["speedup"] == 1 and base["max deviation"] == 0
    for r in patched:
        assert r["FLOP-predicted"] > 1 and r["GFLOPs"] < base["GFLOPs"] and 0 < r["max deviation"] < 0.5


def test_hub_id_downloads_safetensors_else_pt(scene, monkeypatch):
    """No network here: hf_hub_download is replaced by a stand-in serving this folder."""
    import huggingface_hub
    from huggingface_hub.errors import EntryNotFoundError

    from avggt.io import load_state_dict

    asked = []

    def fake_download(repo_id, filename):
        asked.append((repo_id, filename))
        if filename == "model.safetensors":
            raise EntryNotFoundError("no such file")
        return str(scene / "pi3.pt")

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", fake_download)
    state = load_state_dict("someone/Pi3")
    assert asked == [("someone/Pi3", "model.safetensors"), ("someone/Pi3", "model.pt")]
    assert set(state) == set(build("pi3").state_dict())


def vggt_with_field_of_view(path, fov):
    """The VGGT stand-in (seed 0) with its camera head set to predict ``fov`` radians in both
    directions: random weights give negative focals, which no COLMAP camera can hold; a fov of
    0 gives an infinite focal length."""
    torch.manual_seed(0)
    model = build("vggt")
    with torch.no_grad():
        model.camera_head.fc.weight[7:9] = 0
        model.camera_head.fc.bias[7:9] = fov
    save_file(model.state_dict(), path)
    return path


def test_run_colmap_and_preview_of_a_stand_in_run(scene, capsys):
    import pycolmap

    weights = vggt_with_field_of_view(scene / "vggt_fov.safetensors", 1.0)
    out, colmap, preview = scene / "r.npz", scene / "colmap", scene / "preview.png"
    rc = run_cli("run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", weights, "--images", scene / "images",
                 "--width", 70, "--out", out, "--colmap", colmap, "--preview", preview)
    assert rc == 0
    saved = dict(np.load(out))
    model = pycolmap.Reconstruction()
    model.read(str(colmap / "sparse" / "0"))
    assert sorted(i.name for i in model.images.values()) == ["frame_0.png", "frame_1.png", "frame_2.png"]
    for i in range(3):
        image = model.find_image_with_name(f"frame_{i}.png")
        np.testing.assert_allclose(image.cam_from_world().matrix(), saved["extrinsic"][i], atol=1e-6)
        K = saved["intrinsic"][i]
        np.testing.assert_allclose(model.cameras[image.camera_id].params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5], rtol=1e-6)
        assert (colmap / "images" / f"frame_{i}.png").exists()
    keep = saved["conf"] >= np.median(saved["conf"])
    written = np.array(sorted(map(tuple, (p.xyz for p in model.points3D.values()))))
    np.testing.assert_allclose(written, np.array(sorted(map(tuple, saved["points"][keep].astype(np.float64)))), rtol=1e-6)
    assert Image.open(preview).size == (1200, 600)
    printed = capsys.readouterr().out
    assert f"{int(keep.sum())} points" in printed and str(preview) in printed


def test_run_colmap_refuses_unusable_cameras_after_saving_the_npz(scene, capsys):
    rc = run_cli("run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", scene / "vggt.safetensors",
                 "--images", scene / "images", "--width", 70, "--out", scene / "r.npz", "--colmap", scene / "colmap")
    assert rc == 2 and (scene / "r.npz").exists()
    assert "have unusable focal lengths" in capsys.readouterr().err


def test_run_checks_colmap_and_preview_needs_before_the_model(scene, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pycolmap", None)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    for flag, extra in (("--colmap", "colmap"), ("--preview", "plot")):
        rc = run_cli("run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", scene / "nothing.pt",
                     "--images", scene / "images", "--width", 70, flag, scene / "x")
        assert rc == 2 and f"avggt[{extra}]" in capsys.readouterr().err  # before the missing weights are noticed


def test_compare_reports_infinities_instead_of_nan(scene, capsys):
    weights = vggt_with_field_of_view(scene / "vggt_inf.safetensors", 0.0)
    rc = run_cli("run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", weights, "--images", scene / "images",
                 "--width", 70, "--out", scene / "r.npz", "--compare", "--sigma", 2)
    assert rc == 0
    table = capsys.readouterr().out
    row = next(line for line in table.splitlines() if line.startswith("| intrinsic |"))
    assert "both +inf at the same 6 places" in row and "over the 21 finite in both" in row
    assert "nan" not in table
