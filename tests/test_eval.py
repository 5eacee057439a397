"""Agreement and ground-truth evaluation end to end on stand-in models."""

import json

import pytest
import torch
from safetensors.torch import save_file

import avggt
from avggt.cli import main
from avggt.testing import build, make_sensitive
from test_datasets import write_7scenes


def stand_in(family="vggt"):
    torch.manual_seed(0)
    return make_sensitive(build(family)).requires_grad_(False)


@pytest.mark.parametrize("family", ["vggt", "pi3"])
def test_compare_reports_agreement_zero_for_an_exact_config(family, tmp_path):
    model = stand_in(family)
    images = torch.rand(4, 3, 70, 98, generator=torch.Generator().manual_seed(0))
    exact = avggt.AVGGTConfig(sigma=1, t_early=0)
    rows = avggt.compare(model, images, [exact, avggt.AVGGTConfig(sigma=9, mean_weight="count")], json_path=tmp_path / "c.json")
    original, same, fast = rows
    assert original["config"] == "original" and not avggt.is_patched(model)
    assert same["rot_err"] < 1e-3 and same["points_rel"] < 1e-5 and same["depth_rel"] < 1e-5 and same["conf_spearman"] > 0.9999
    assert fast["points_rel"] > 10 * same["points_rel"] and fast["GFLOPs"] < original["GFLOPs"]
    assert json.loads((tmp_path / "c.json").read_text())[2]["config"] == "sigma=9"


def test_eval_cli_on_a_7scenes_folder(tmp_path, capsys):
    write_7scenes(tmp_path / "chess", frames=4)
    save_file(build("vggt").state_dict(), tmp_path / "w.safetensors")
    rc = main(["eval", "--dataset", str(tmp_path / "chess"), "--format", "7scenes", "--model", "vggt",
               "--model-class", "avggt.testing:VGGT", "--weights", str(tmp_path / "w.safetensors"),
               "--configs", "vggt_sigma4", "vggt_sigma9", "--width", "70", "--out", str(tmp_path / "res" / "eval")])
    assert rc == 0
    rows = json.loads((tmp_path / "res" / "eval.json").read_text())
    assert [r["config"] for r in rows] == ["original", "vggt_sigma4", "vggt_sigma9"]
    for row in rows:
        for key in ("RRA@30", "RTA@30", "AUC@30", "ATE", "RPE_t", "RPE_r", "Acc", "Comp", "NC", "seconds", "GFLOPs"):
            assert key in row and row[key] == row[key], key  # present and not NaN
        assert 0 <= row["AUC@30"] <= 100 and row["Acc"] >= 0
    assert (tmp_path / "res" / "eval.csv").read_text().startswith("scene,config,frames")
    assert "| chess/seq-01 | vggt_sigma9 |" in capsys.readouterr().out


def test_eval_cli_images_format_is_agreement(tmp_path):
    write_7scenes(tmp_path / "s", frames=3)
    folder = tmp_path / "s" / "seq-01"
    for f in folder.glob("*.depth.png"):
        f.unlink()
    save_file(build("pi3").state_dict(), tmp_path / "w.safetensors")
    rc = main(["eval", "--dataset", str(folder), "--format", "images", "--model", "pi3", "--model-class", "avggt.testing:Pi3",
               "--weights", str(tmp_path / "w.safetensors"), "--configs", "pi3_sigma4", "--width", "70", "--out", str(tmp_path / "e")])
    assert rc == 0
    rows = json.loads((tmp_path / "e.json").read_text())
    assert rows[1]["config"] == "pi3_sigma4" and "points_rel" in rows[1]


def test_eval_cli_rejects_an_unknown_config(tmp_path, capsys):
    write_7scenes(tmp_path / "c", frames=2)
    rc = main(["eval", "--dataset", str(tmp_path / "c"), "--format", "7scenes", "--model", "vggt", "--model-class",
               "avggt.testing:VGGT", "--weights", str(tmp_path / "none.safetensors"), "--configs", "vggt_sigma5"])
    assert rc == 2 and "neither a file nor one of" in capsys.readouterr().err


def test_eval_cli_with_icp_reports_its_fitness(tmp_path):
    write_7scenes(tmp_path / "chess", frames=3)
    save_file(build("vggt").state_dict(), tmp_path / "w.safetensors")
    out = tmp_path / "eval"
    rc = main(["eval", "--dataset", str(tmp_path / "chess"), "--format", "7scenes", "--model", "vggt",
               "--model-class", "avggt.testing:VGGT", "--weights", str(tmp_path / "w.safetensors"), "--configs", "vggt_sigma4",
               "--width", "70", "--point-stride", "2", "--icp", "0.1", "--out", str(out)])
    assert rc == 0
    rows = json.loads(out.with_suffix(".json").read_text())
    assert all(0 <= r["ICP_fitness"] <= 1 and r["Acc"] >= 0 for r in rows)
    # An ICP threshold nothing falls within: fitness 0, the Sim(3) alignment's metrics unchanged.
    from avggt.eval import point_metrics
    from test_metrics import surface

    gt = surface(20)[None]
    valid = torch.ones(gt.shape[:-1], dtype=torch.bool)
    pred = gt * 2 + 0.3 * torch.rand(gt.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    plain, none_close = point_metrics(pred, gt, valid, 1), point_metrics(pred, gt, valid, 1, icp_threshold=1e-9)
    assert none_close.pop("ICP_fitness") == 0.0 and none_close == plain


def test_eval_cli_on_a_7scenes_folder_with_16_pixel_patches(tmp_path):
    """VGGT-Omega's images and ground-truth points are sized in 16-pixel patches, not 14."""
    write_7scenes(tmp_path / "chess", frames=3)
    rc = main(["eval", "--dataset", str(tmp_path / "chess"), "--format", "7scenes", "--model", "vggt_omega",
               "--weights", "random", "--configs", "vggt_omega", "--width", "64", "--quiet", "--out", str(tmp_path / "eval")])
    assert rc == 0
    rows = json.loads((tmp_path / "eval.json").read_text())
    assert [r["config"] for r in rows] == ["original", "vggt_omega"]
    assert all(r["Acc"] == r["Acc"] and r["Acc"] >= 0 for r in rows)  # point metrics computed, not NaN
