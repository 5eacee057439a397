"""``avggt run`` end to end on stand-in models and checkpoints written here; ``avggt demo`` in small."""

import argparse
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file, save_file

import avggt
import avggt.weights
from avggt.cli import main
from avggt.demo import run_demo
from avggt.inference import predict
from avggt.images import load_images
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


@pytest.mark.slow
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
    ("wrong_weights", "are a pi3 checkpoint (keys such as 'decoder.*'), not vggt: run with --model pi3"),
    ("unfitting_weights", "do not fit VGGT"),
    ("missing_weights", "does not exist"),
    ("pickle", "not a plain-tensor checkpoint"),
    ("junk_pt", "is not a PyTorch checkpoint: it is neither the zip archive torch.save writes nor a pickle"),
    ("no_package", "cannot import vggt.models.vggt"),
    ("bad_width", "width must be a positive multiple of 14"),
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
    elif case == "unfitting_weights":
        weights = scene / "partial.safetensors"
        save_file({k: v for k, v in load_file(scene / "vggt.safetensors").items() if "camera_head" not in k}, weights)
    elif case == "junk_pt":
        weights = scene / "junk.pt"
        weights.write_bytes(b"\x00\x01junk" * 100)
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


@pytest.mark.slow
def test_python_dash_m_works():
    done = subprocess.run([sys.executable, "-m", "avggt", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "demo" in done.stdout and "run" in done.stdout


@pytest.mark.slow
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
    from huggingface_hub.errors import EntryNotFoundError, LocalEntryNotFoundError

    from avggt.weights import load_state_dict

    asked = []

    def fake_download(repo_id, filename, local_files_only=False):
        asked.append((repo_id, filename, local_files_only))
        if local_files_only:
            raise LocalEntryNotFoundError("not in the cache")
        if filename == "model.safetensors":
            raise EntryNotFoundError("no such file")
        return str(scene / "pi3.pt")

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", fake_download)
    monkeypatch.setattr(avggt.weights, "_hub_reachable", lambda: None)
    state = load_state_dict("someone/Pi3")
    assert asked == [("someone/Pi3", "model.safetensors", True), ("someone/Pi3", "model.pt", True),
                     ("someone/Pi3", "model.safetensors", False), ("someone/Pi3", "model.pt", False)]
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
    assert f"{int(keep.sum()):,} points" in printed and str(preview) in printed


def test_run_writes_every_output_it_can_when_colmap_is_refused(scene, capsys):
    """Random cameras have unusable focals: COLMAP is refused, the npz, PLY and preview are still written, exit 1."""
    out, ply, preview = scene / "r.npz", scene / "p.ply", scene / "preview.png"
    rc = run_cli("run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", scene / "vggt.safetensors",
                 "--images", scene / "images", "--width", 70, "--out", out, "--colmap", scene / "colmap", "--ply", ply,
                 "--preview", preview, "--quiet")
    captured = capsys.readouterr()
    assert rc == 1 and out.exists() and ply.exists() and preview.exists()
    assert "--colmap" in captured.err and "have unusable focal lengths" in captured.err
    assert f"wrote {preview}" in captured.out and f"wrote {ply}" in captured.out
    assert captured.err.count("avggt run:") == 1  # the one failure, and no progress lines under --quiet


def test_run_checks_colmap_and_preview_needs_before_the_model(scene, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pycolmap", None)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    for flag, extra in (("--colmap", "colmap"), ("--preview", "plot")):
        rc = run_cli("run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", scene / "nothing.pt",
                     "--images", scene / "images", "--width", 70, flag, scene / "x")
        assert rc == 2 and f"avggt[{extra}]" in capsys.readouterr().err  # before the missing weights are noticed


@pytest.mark.slow
def test_compare_reports_infinities_instead_of_nan(scene, capsys):
    weights = vggt_with_field_of_view(scene / "vggt_inf.safetensors", 0.0)
    rc = run_cli("run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", weights, "--images", scene / "images",
                 "--width", 70, "--out", scene / "r.npz", "--compare", "--sigma", 2)
    assert rc == 0
    table = capsys.readouterr().out
    row = next(line for line in table.splitlines() if line.startswith("| intrinsic |"))
    assert "both +inf at the same 6 places" in row and "over the 21 finite in both" in row
    assert "nan" not in table


@pytest.mark.parametrize("flags,message", [
    (["--sigma", 0], "--sigma must be a positive integer"),
    (["--config", "pi3_sigma4"], "config 'pi3_sigma4' is for pi3, but --model is vggt; configs for vggt: vggt"),
    (["--out", "nodir/r.npz"], "--out nodir/r.npz: the folder nodir does not exist"),
    (["--ply", "nodir/p.ply"], "--ply nodir/p.ply: the folder nodir does not exist"),
    (["--every", 0], "--every and --max-frames must be positive integers"),
])
def test_run_checks_arguments_before_reading_weights(scene, capsys, monkeypatch, flags, message):
    """The weights do not exist: an argument error must come first."""
    monkeypatch.chdir(scene)
    rc = run_cli("run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", scene / "nothing.pt",
                 "--images", scene / "images", "--width", 70, *flags)
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "nothing.pt" not in err


def test_run_takes_a_shell_expanded_list_of_files_and_samples_them(scene):
    files = sorted((scene / "images").iterdir())
    rc = run_cli("run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", scene / "vggt.safetensors",
                 "--images", *files, "--every", 2, "--width", 70, "--out", scene / "two", "--quiet")
    assert rc == 0
    saved = np.load(scene / "two.npz")
    want = load_images([files[0], files[2]], width=70).numpy()
    np.testing.assert_array_equal(saved["images"], want)


@pytest.mark.parametrize("family,cls,size", [
    pytest.param("vggt_omega", "VGGTOmega", 64, marks=pytest.mark.slow), ("da3", "DepthAnything3Net", 70), ("mapanything", "MapAnything", 70),
])
def test_run_newer_families_from_checkpoints(scene, family, cls, size):
    """Each newer family's stand-in through ``avggt run``: what the patched model predicts is what is written."""
    torch.manual_seed(2)
    model = build(family)
    save_file(model.state_dict(), scene / f"{family}.safetensors")
    out = scene / f"{family}.npz"
    rc = run_cli("run", "--model", family, "--model-class", f"avggt.testing:{cls}", "--weights", scene / f"{family}.safetensors",
                 "--images", scene / "images", "--width", size, "--out", out, "--quiet")
    assert rc == 0
    saved = np.load(out)
    avggt.patch_model(model, sigma=4)
    images = load_images(sorted((scene / "images").iterdir()), width=size, patch=16 if family == "vggt_omega" else 14)
    want = predict(model, family, images)
    assert saved["points"].shape == (3, *images.shape[-2:], 3)
    np.testing.assert_allclose(saved["points"], want["points"].numpy(), rtol=1e-5, atol=1e-6)


def test_weights_random_uses_the_stand_in_when_upstream_is_missing(scene, capsys):
    rc = run_cli("run", "--model", "pi3", "--weights", "random", "--images", scene / "images", "--width", 70,
                 "--out", scene / "r.npz", "--quiet")
    printed = capsys.readouterr().out
    assert rc == 0 and (scene / "r.npz").exists()
    assert "avggt's small stand-in pi3" in printed and "cannot import pi3.models.pi3" in printed


def test_run_prints_settings_times_and_memory(scene, capsys):
    rc = run_cli("run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", scene / "vggt.safetensors",
                 "--images", scene / "images", "--width", 70, "--out", scene / "r.npz", "--config", "vggt_sigma9",
                 "--memory", "chunked")
    printed = capsys.readouterr()
    assert rc == 0
    assert "AVGGT: vggt, sigma 9 (strides 3x3), t_early 9" in printed.out and "backend" in printed.out
    assert "memory chunked" in printed.out
    assert "load " in printed.out and "AVGGT forward" in printed.out and "peak RSS" in printed.out
    assert "... loading vggt weights" in printed.err  # stderr is not a terminal here: status lines, no bar


def test_run_takes_the_memory_mode_of_its_config_unless_told(scene, capsys, tmp_path):
    config = tmp_path / "chunked.json"
    config.write_text(json.dumps({**json.loads((avggt.config.configs_dir() / "vggt_sigma9.json").read_text()), "memory": "chunked"}))
    common = ("run", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", scene / "vggt.safetensors",
              "--images", scene / "images", "--width", 70, "--out", scene / "r.npz", "--quiet")
    assert run_cli(*common, "--config", config) == 0
    assert "memory chunked" in capsys.readouterr().out
    assert run_cli(*common) == 0
    assert "memory heads" in capsys.readouterr().out
    assert run_cli(*common, "--config", config, "--memory", "bf16") == 0
    assert "memory bf16" in capsys.readouterr().out


def test_hub_offline_says_so_quickly(monkeypatch, tmp_path):
    """HF_HUB_OFFLINE set and nothing cached: no retries, advice instead."""
    from huggingface_hub import constants

    from avggt.weights import HubUnreachable, load_state_dict

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path))
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path))
    with pytest.raises(HubUnreachable, match="could not reach the Hugging Face hub.*pass a local file.*HF_HUB_OFFLINE=1"):
        load_state_dict("someone/model")


def test_hub_unreachable_is_found_in_seconds(monkeypatch, tmp_path):
    """A hub endpoint nobody answers (a closed local port): refused at once, no 50 s of retries."""
    from huggingface_hub import constants

    from avggt.weights import HubUnreachable, load_state_dict

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path))
    monkeypatch.setattr(constants, "ENDPOINT", "http://127.0.0.1:9")
    for var in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy"):
        monkeypatch.delenv(var, raising=False)
    import time

    start = time.perf_counter()
    with pytest.raises(HubUnreachable, match="127.0.0.1"):
        load_state_dict("someone/model")
    assert time.perf_counter() - start < 10


def test_table_cells_read_as_the_readme():
    from avggt.cli.formatting import table

    text = table([{"seconds": 69870.0, "fits": True, "frames": 2000, "max deviation": 5.1e-07, "rot_err": 0.25}])
    assert "69,870" in text and "| yes |" in text and "2,000" in text and "5.1e-07" in text
    assert "e+" not in text and "True" not in text
    assert "time (s)" in text and "max deviation (relative)" in text and "rot_err (deg)" in text


def test_help_shows_every_flag_with_help_and_an_example():
    from avggt.cli import parser

    top = parser()
    commands = top._subparsers._group_actions[0].choices
    assert set(commands) == {"demo", "run", "eval", "analyze", "plan", "view"}
    for name, sub in commands.items():
        for action in sub._actions:
            if action.dest != "help":
                assert action.help, f"avggt {name} {action.option_strings} has no help text"
        text = sub.format_help()
        assert "example:" in text and f"avggt {name}" in text.split("example:")[1]
        assert "(default:" in text
    run_help = commands["run"].format_help()
    assert "(default: result.npz)" in run_help and "random" in run_help


def test_every_family_is_a_choice_of_run_eval_and_plan():
    from avggt.cli import parser

    families = {"vggt", "pi3", "pi3x", "vggt_omega", "da3", "mapanything", "streamvggt", "stream3r", "worldmirror"}
    commands = parser()._subparsers._group_actions[0].choices
    for name in ("run", "eval", "plan", "analyze"):
        model = next(a for a in commands[name]._actions if a.dest == "model")
        assert set(model.choices) == families


@pytest.mark.parametrize("family", ["vggt", "mapanything"])
def test_analyze_random_says_how_many_images_and_adds_json(scene, capsys, monkeypatch, family):
    monkeypatch.chdir(scene)
    rc = run_cli("analyze", "--model", family, "--weights", "random", "--images", scene / "images", "--max-frames", 2,
                 "--width", 70, "--out", "report", "--quiet")
    captured = capsys.readouterr()
    assert rc == 0 and (scene / "report.json").exists() and not (scene / "report").exists()
    assert "using 2 of 3 images" in captured.err and "layers 0..-1" not in captured.out
    assert json.loads((scene / "report.json").read_text())["images"] == ["frame_0.png", "frame_1.png"]


def test_view_random_result_has_what_the_viewer_needs():
    from avggt.results import REQUIRED
    from avggt.viewer import random_result

    arrays, what = random_result("vggt")
    assert all(k in arrays for k in REQUIRED) and "random weights" in what


@pytest.mark.slow
def test_python_dash_m_run_on_a_video(tmp_path):
    """As a person runs it: a video written here, ``python -m avggt run`` on it, every 2nd frame, at most 3."""
    av = pytest.importorskip("av")
    video = tmp_path / "clip.mp4"
    with av.open(str(video), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = 96, 64, "yuv420p"
        for i in range(7):
            frame = np.full((64, 96, 3), 30 * i, dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    done = subprocess.run([sys.executable, "-m", "avggt", "run", "--model", "vggt", "--weights", "random", "--images", str(video),
                           "--every", "2", "--max-frames", "3", "--width", "70", "--out", str(tmp_path / "r.npz"), "--quiet"],
                          capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    saved = np.load(tmp_path / "r.npz")
    assert saved["images"].shape[:2] == (3, 3)
    means = saved["images"].mean(axis=(1, 2, 3)) * 255
    np.testing.assert_allclose(means, [0, 60, 120], atol=6)  # frames 0, 2, 4
    assert done.stderr == ""


def test_eval_images_on_a_family_without_cameras_or_depth(scene, capsys):
    """MapAnything's stand-in predicts world points only: agreement on what there is, no KeyError."""
    rc = run_cli("eval", "--dataset", scene / "images", "--format", "images", "--model", "mapanything", "--weights", "random",
                 "--width", 70, "--out", scene / "ev", "--quiet")
    printed = capsys.readouterr().out
    assert rc == 0 and (scene / "ev.json").exists()
    rows = json.loads((scene / "ev.json").read_text())
    assert [r["config"] for r in rows] == ["original", "mapanything"] and 0 < rows[1]["points_rel"] < 1
    assert "point error (relative to scale)" in printed and "time (s)" in printed


def test_colmap_with_two_images_of_one_name_is_refused_before_the_weights(scene, capsys):
    (scene / "other").mkdir()
    Image.open(scene / "images" / "frame_0.png").save(scene / "other" / "frame_0.png")
    rc = run_cli("run", "--model", "vggt", "--weights", scene / "nothing.pt", "--images", scene / "images" / "frame_0.png",
                 scene / "other" / "frame_0.png", "--width", 70, "--colmap", scene / "colmap", "--out", scene / "r.npz")
    err = capsys.readouterr().err
    assert rc == 2 and "some of these images share one" in err and "nothing.pt" not in err


# ---- the second pass (issue 32): what a new user tripped over -------------------------------


def test_two_outputs_of_one_path_are_refused_before_any_work(scene, capsys, monkeypatch):
    monkeypatch.setattr(avggt.weights, "build_model", lambda *a, **k: pytest.fail("the model was loaded"))
    rc = run_cli("run", "--model", "vggt", "--weights", "random", "--images", scene / "images", "--width", 70,
                 "--out", scene / "same.npz", "--ply", scene / "same.npz")
    assert rc == 2 and "--out and --ply both write" in capsys.readouterr().err
    assert not (scene / "same.npz").exists()


def test_a_memory_mode_the_family_refuses_is_said_before_loading(scene, capsys, monkeypatch):
    monkeypatch.setattr(avggt.weights, "build_model", lambda *a, **k: pytest.fail("the model was loaded"))
    for family, memory in (("pi3x", "bf16"), ("da3", "offload"), ("mapanything", "offload")):
        rc = run_cli("run", "--model", family, "--weights", "random", "--images", scene / "images", "--memory", memory)
        err = capsys.readouterr().err
        assert rc == 2 and f"--memory {memory} is not supported for {family}" in err and "it takes all, heads, chunked" in err
    assert run_cli("plan", "--model", "pi3x", "--memory", "bf16") == 2
    assert "--memory bf16 is not supported for pi3x" in capsys.readouterr().err


def test_a_config_of_another_family_lists_only_this_familys_configs(scene, capsys):
    rc = run_cli("run", "--model", "vggt", "--weights", "random", "--images", scene / "images", "--config", "vggt_omega")
    err = capsys.readouterr().err
    listed = err.split("configs for vggt: ")[1].split(", ")
    assert rc == 2 and "vggt_sigma4" in listed and not any(c.startswith(("vggt_omega", "pi3", "da3", "mapanything")) for c in listed)


def test_mixed_image_sizes_say_how_to_fix_them(scene, capsys):
    Image.new("RGB", (80, 60)).save(scene / "images" / "small.png")
    assert run_cli("run", "--model", "vggt", "--weights", "random", "--images", scene / "images") == 2
    err = capsys.readouterr().err
    assert "images must all have one size" in err and "Resize them to one size first" in err and "--width" in err


def test_the_npz_says_what_it_holds_and_how_it_was_made(scene):
    out = scene / "r.npz"
    assert run_cli("run", "--model", "vggt", "--weights", "random", "--images", scene / "images", "--width", 70,
                   "--out", out, "--sigma", 9, "--t-early", 3, "--quiet") == 0
    saved = np.load(out)
    assert list(saved["names"]) == ["frame_0.png", "frame_1.png", "frame_2.png"]
    settings = json.loads(str(saved["settings"]))
    assert settings["model"] == "vggt" and settings["weights"] == "random"
    assert settings["avggt"]["sigma"] == 9 and settings["avggt"]["t_early"] == 3 and settings["avggt"]["memory"] == "heads"


def test_t_early_reaches_run_eval_and_plan(scene, capsys, monkeypatch):
    assert run_cli("run", "--model", "vggt", "--weights", "random", "--images", scene / "images", "--width", 70,
                   "--out", scene / "r.npz", "--t-early", 5, "--quiet") == 0
    assert "t_early 5," in capsys.readouterr().out
    assert run_cli("run", "--model", "vggt", "--weights", "random", "--images", scene / "images", "--t-early", -1) == 2
    assert "--t-early must be a non-negative integer" in capsys.readouterr().err
    import importlib

    planning = importlib.import_module("avggt.planning.plan")  # the module (the package's name plan is the function)

    patched = []
    monkeypatch.setattr(planning, "patch_model", lambda model, **settings: patched.append(settings) or avggt.patch_model(model, **settings))
    monkeypatch.setattr(planning, "forward_cost", _gb_a_frame)
    assert run_cli("plan", "--model", "vggt", "--frames", 2, "--sigmas", 4, 9, "--t-early", 0, "--quiet") == 0
    assert [p.get("t_early") for p in patched] == [0, 0, 0]  # the original, then AVGGT(4) and AVGGT(9) without G2F
    capsys.readouterr()
    gflops = []
    for t_early in ([], ["--t-early", 2]):  # the preset's 9 converted layers, then 2: more subsampled global layers
        assert run_cli("eval", "--dataset", scene / "images", "--format", "images", "--model", "vggt", "--weights", "random",
                       "--width", 70, "--configs", "vggt_sigma4", *t_early, "--out", scene / "ev", "--quiet") == 0
        gflops.append(json.loads((scene / "ev.json").read_text())[1]["GFLOPs"])
    assert gflops[1] > gflops[0]


def _gb_a_frame(model, fake, frames, *args, segments=None, **kwargs):
    """A planned forward that takes no time: 1 FLOP and 1 GB a frame."""
    if segments is not None:
        segments[("", "")] = frames * 10**9
    return 1, frames * 10**9


def test_plan_shows_progress_only_once_it_takes_a_while(capsys, monkeypatch):
    """A line a traced forward on stderr once the plan has run PLAN_QUIET_S (2 s), none before
    nor with --quiet."""
    import importlib

    monkeypatch.setattr(importlib.import_module("avggt.planning.plan"), "forward_cost", _gb_a_frame)
    assert run_cli("plan", "--model", "pi3", "--frames", 100, "--sigmas", 4) == 0
    assert "avggt plan:" not in capsys.readouterr().err  # a plan of no time says nothing
    monkeypatch.setattr(avggt.cli.plan, "PLAN_QUIET_S", -1.0)
    assert run_cli("plan", "--model", "pi3", "--frames", 100, "--sigmas", 4, "--quiet") == 0
    assert "avggt plan:" not in capsys.readouterr().err
    assert run_cli("plan", "--model", "pi3", "--frames", 100, "--sigmas", 4) == 0
    lines = capsys.readouterr().err.splitlines()
    assert all(line.endswith(" s so far)") for line in lines)
    traced = [line.split(" (")[0] for line in lines]  # three small counts a setting, 100 frames read off their fits
    assert traced == [f"avggt plan: {setting}: tracing {n} frames" for setting in ("original", "AVGGT(4)") for n in (16, 24, 9)]


def test_plans_help_names_its_own_default_memory_mode():
    help_text = parser_help("plan")
    assert "memory mode (default: heads)" in help_text and "--config" not in help_text


def parser_help(command):
    from avggt.cli import parser

    sub = next(a for a in parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[command].format_help()


def test_memory_help_has_one_line_a_mode():
    lines = parser_help("run").splitlines()
    for mode, exact in avggt.MEMORY_MODES.items():
        assert any(line.strip().startswith(f"{mode}: ") and line.rstrip().endswith("exact)" if exact else "lossy)") for line in lines), mode


def test_the_status_line_goes_above_the_bar(scene, capsys, monkeypatch):
    """On a terminal the bar counts the global layers during a forward, and the status line
    is printed above it, not into it."""
    import avggt.cli.progress

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    posted = []
    real = avggt.cli.progress.Feedback._layer
    monkeypatch.setattr(avggt.cli.progress.Feedback, "_layer", lambda self, what, done, total: posted.append((what, done, total)) or real(self, what, done, total))
    assert run_cli("run", "--model", "vggt", "--weights", "random", "--images", scene / "images", "--width", 70,
                   "--out", scene / "r.npz") == 0
    err = capsys.readouterr().err
    status = next(line for line in err.replace("\r", "\n").splitlines() if "frames -> 70x42 pixels" in line)
    assert status.startswith("3 frames -> 70x42 pixels")  # its own line, not after a bar
    assert ("the AVGGT model", 24, 24) in posted and posted.count(("the AVGGT model", 1, 24)) == 1


def test_constant_confidence_says_every_point_was_kept(scene, capsys, monkeypatch):
    from avggt import inference

    original = inference.predict

    def flat_confidence(*args, **kwargs):
        out = original(*args, **kwargs)
        out["conf"] = torch.ones_like(out["conf"])
        return out

    monkeypatch.setattr(inference, "predict", flat_confidence)
    assert run_cli("run", "--model", "vggt", "--weights", "random", "--images", scene / "images", "--width", 70,
                   "--out", scene / "r.npz", "--ply", scene / "p.ply", "--quiet") == 0
    assert "(8,820 points: all the finite ones, the confidence being one value everywhere)" in capsys.readouterr().out


def test_a_preview_of_every_familys_random_run(scene, capsys):
    pytest.importorskip("matplotlib")
    for family in ("vggt", "pi3", "vggt_omega", "da3", "mapanything"):
        png = scene / f"{family}.png"
        width = 64 if family == "vggt_omega" else 70
        stand_in = ["--model-class", "avggt.testing:DepthAnything3Net"] if family == "da3" else []  # not the real DA3-Large
        rc = run_cli("run", "--model", family, "--weights", "random", *stand_in, "--images", scene / "images", "--width", width,
                     "--out", scene / f"{family}.npz", "--preview", png, "--quiet")
        printed = capsys.readouterr()
        assert rc == 0 and png.stat().st_size > 10_000, (family, printed.err)


# ---- the third pass (issue 39): what a new user still tripped over --------------------------


def test_colmap_of_a_model_without_cameras_says_so(scene, capsys):
    """MapAnything's stand-in predicts world points only: --colmap names what is missing (not
    a bare KeyError: 'local_points'), and the npz is still written."""
    rc = run_cli("run", "--model", "mapanything", "--weights", "random", "--images", scene / "images", "--width", 70,
                 "--out", scene / "m.npz", "--colmap", scene / "colmap", "--quiet")
    err = capsys.readouterr().err
    assert rc == 1 and (scene / "m.npz").exists()
    assert "a COLMAP model needs cameras, and this model's outputs have no 'extrinsic' nor 'intrinsic'" in err
    assert "they hold conf, points" in err and "KeyError" not in err


def test_random_weights_are_seeded_so_two_runs_agree(scene):
    """Two identical ``--weights random`` runs write identical outputs (before: extrinsics
    differing by up to 1.7); another ``--seed`` gives another model."""
    common = ("run", "--model", "vggt", "--weights", "random", "--images", scene / "images", "--width", 70, "--quiet")
    for name, seed in (("a", []), ("b", []), ("c", ["--seed", 1])):
        assert run_cli(*common, "--out", scene / f"{name}.npz", *seed) == 0
    a, b, c = (np.load(scene / f"{name}.npz") for name in "abc")
    for key in ("extrinsic", "intrinsic", "depth", "points", "conf"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.allclose(a["extrinsic"], c["extrinsic"])
    assert json.loads(str(a["settings"]))["seed"] == 0 and json.loads(str(c["settings"]))["seed"] == 1


def test_compare_gives_the_rounds_spread_and_caveats(scene, capsys, monkeypatch):
    """--compare times the original and AVGGT in turns, each clock read after the device is
    synchronized (issue 38), and says how far apart the rounds' speedups are, with the caveats
    of a short run and random weights."""
    import avggt.bench

    synced = []
    real = avggt.bench.synchronize
    monkeypatch.setattr(avggt.bench, "synchronize", lambda device: synced.append(str(device)) or real(device))
    monkeypatch.setattr(avggt.cli.run, "SHORT_FORWARD_S", 1e9)  # every forward "short", however busy the machine
    rc = run_cli("run", "--model", "vggt", "--weights", "random", "--images", scene / "images", "--width", 70,
                 "--out", scene / "r.npz", "--compare", "--repeats", 2, "--quiet")
    printed = capsys.readouterr().out
    assert rc == 0 and synced == ["cpu"] * 8  # before and after each of 2 rounds of 2 forwards
    line = next(line for line in printed.splitlines() if line.startswith("original "))
    assert "(medians of 2 rounds in turns), speedup" in line and "x (its rounds: " in line
    assert "caveat: a forward under 1e+09 s is mostly fixed costs" in printed
    assert "with random weights the deviations show the patched maths ran" in printed


def test_the_timing_in_turns_synchronizes_cuda_before_each_clock(monkeypatch):
    """A fake device: ``torch.cuda.synchronize`` recorded, each forward between two syncs."""
    import avggt.bench

    events = []
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: events.append(("sync", str(device))))
    found = avggt.bench.measure_in_turns({"a": lambda: events.append("setup a"), "b": lambda: events.append("setup b")},
                                         lambda: events.append("call") or 7, repeats=2, device="cuda", count=False)
    one = ["sync", "call", "sync"]
    kinds = [e[0] if isinstance(e, tuple) else e for e in events]
    assert kinds == (["setup a", *one, "setup b", *one]) * 2
    assert {e[1] for e in events if isinstance(e, tuple)} == {"cuda"}
    assert found["a"].output == 7 and len(found["b"].times) == 2 and found["a"].flops == 0


def test_comparison_caveats_follow_the_numbers():
    from avggt.bench import Measurement
    from avggt.cli.run import comparison

    steady = comparison(Measurement(2.0, [2.0, 2.1, 1.9], 0, None), Measurement(1.0, [1.0, 1.05, 0.95], 0, None), False)
    assert "speedup 2.00x (its rounds: 2.00x to 2.00x)" in steady and "caveat" not in steady and "random" not in steady
    busy = comparison(Measurement(2.0, [2.0, 8.0, 1.0], 0, None), Measurement(1.0, [1.0, 1.0, 1.0], 0, None), False)
    assert "its rounds: 1.00x to 8.00x" in busy and "the machine's load changed" in busy
    once = comparison(Measurement(2.0, [2.0], 0, None), Measurement(1.0, [1.0], 0, None), True)
    assert "one round: no spread" in once and "random weights" in once
    short = comparison(Measurement(0.2, [0.2, 0.2], 0, None), Measurement(0.1, [0.1, 0.1], 0, None), False)
    assert "caveat: a forward under 0.5 s is mostly fixed costs" in short and "load changed" not in short


def test_numbers_from_a_thousand_are_grouped_alike():
    from avggt.cli.formatting import table

    text = table([{"a": 5176.0, "b": 10352.0, "c": 5176, "d": 999.5, "e": 0.04}])
    assert "| 5,176 | 10,352 | 5,176 | 999.5 | 0.04 |" in text


def test_plan_progress_says_each_trace_starts_now(capsys, monkeypatch):
    """Each line is printed as its trace starts and says so, with the one before's time."""
    import importlib

    monkeypatch.setattr(importlib.import_module("avggt.planning.plan"), "forward_cost", _gb_a_frame)
    monkeypatch.setattr(avggt.cli.plan, "PLAN_QUIET_S", -1.0)
    assert run_cli("plan", "--model", "pi3", "--frames", 100, "--sigmas", 4) == 0
    lines = capsys.readouterr().err.splitlines()
    assert lines[0].startswith("avggt plan: original: tracing 16 frames (starts now, ")
    assert all("(starts now; the trace before took " in line for line in lines[1:]) and len(lines) == 6


def test_streamvggt_chunked_without_stream_says_what_the_user_did(scene, capsys, monkeypatch):
    monkeypatch.setattr(avggt.weights, "build_model", lambda *a, **k: pytest.fail("the model was loaded"))
    for stream in ([], ["--stream"]):
        rc = run_cli("run", "--model", "streamvggt", "--weights", "random", "--images", scene / "images", "--memory", "chunked", *stream)
        err = capsys.readouterr().err
        assert rc == 2 and "--memory chunked is not supported for streamvggt" in err
        assert "whether it runs the whole sequence at once or a frame a step with --stream" in err and "it takes all, heads" in err


def test_top_level_help_names_every_family():
    from avggt.cli import parser

    text = parser().format_help()
    for name in ("VGGT", "StreamVGGT", "pi3", "VGGT-Omega", "Depth Anything 3", "MapAnything"):
        assert name in text


def test_a_mistyped_folder_says_it_does_not_exist(scene, capsys):
    assert run_cli("run", "--model", "vggt", "--weights", "random", "--images", scene / "imagse") == 2
    err = capsys.readouterr().err
    assert "no images" in err and f"{scene / 'imagse'} does not exist" in err
    (scene / "empty").mkdir()
    assert run_cli("run", "--model", "vggt", "--weights", "random", "--images", scene / "empty") == 2
    assert "does not exist" not in capsys.readouterr().err


def test_a_video_without_pictures_says_so(tmp_path, capsys):
    av = pytest.importorskip("av")
    sound = tmp_path / "sound.mp4"
    with av.open(str(sound), "w") as container:
        stream = container.add_stream("aac", rate=8000)
        stream.layout = "mono"
        for i in range(4):
            frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            frame.sample_rate, frame.pts = 8000, i * 1024
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    assert run_cli("run", "--model", "vggt", "--weights", "random", "--images", sound, "--width", 70) == 2
    err = capsys.readouterr().err
    assert f"video {sound} has no video stream (its streams: audio)" in err and "tuple index" not in err


@pytest.mark.parametrize("command", ["run", "plan", "eval"])
def test_t_early_beyond_the_familys_global_layers_is_refused_before_building(scene, capsys, monkeypatch, command):
    monkeypatch.setattr(avggt.weights, "build_model", lambda *a, **k: pytest.fail("the model was loaded"))
    import importlib

    monkeypatch.setattr(importlib.import_module("avggt.planning.plan"), "planned_model", lambda *a: pytest.fail("the model was built"))
    flags = {"run": ["--images", scene / "images"], "eval": ["--dataset", scene / "images", "--format", "images"], "plan": []}[command]
    weights = [] if command == "plan" else ["--weights", "random"]
    assert run_cli(command, "--model", "pi3", *weights, *flags, "--t-early", 99) == 2
    assert "--t-early 99 is more than pi3 has global layers (at most 18): give 0..18" in capsys.readouterr().err


def test_each_familys_global_layer_count_holds_its_released_model():
    """:attr:`Family.global_layers` (what --t-early is checked against before a build) is at
    least the global layers of the family's stand-in at the released size."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    from avggt.adapters import FAMILIES
    from avggt.adapters.registry import detect
    from avggt.planning.fake import build_fake

    for fam in FAMILIES.values():
        released = build_fake(lambda: build(fam.stand_in, **fam.stand_in_sizes), FakeTensorMode())
        assert len(detect(released).global_blocks()) <= fam.global_layers, fam.name
        assert len(detect(build(fam.stand_in)).global_blocks()) <= fam.global_layers, fam.name
