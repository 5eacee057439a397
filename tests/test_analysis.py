"""The analysis toolkit on planted attention patterns and stand-in models."""

import pytest
import torch
from PIL import Image

import avggt
from avggt.analysis import (
    attention_stats, capture, parse_sweep, plot_layer_attention, plot_layer_curves, rotate_back, stay_shares,
    suggest_schedule, sweep,
)
from avggt.selection import Layout
from avggt.testing import build, make_sensitive, random_images

LAYOUT = Layout(batch=1, frames=3, grid=(4, 5), specials=5)


def planted(kind, heads=2, dim=16, seed=0):
    """q, k [heads, T, dim] with a known pattern over the patch tokens of LAYOUT."""
    gen = torch.Generator().manual_seed(seed)
    T, P, n_w = LAYOUT.num_tokens, LAYOUT.tokens_per_frame, LAYOUT.grid[1]
    token = torch.arange(T)
    cell = (token % P) - LAYOUT.specials
    if kind == "diagonal":  # keys equal queries, random directions, distinct lengths: each token's own key wins
        length = 8 + 0.05 * torch.randperm(T, generator=gen).float()[:, None]
        q = length * torch.nn.functional.normalize(torch.randn(heads, T, dim, generator=gen), dim=-1)
        return q, q.clone()
    if kind == "row":  # logits depend only on whether query and key share an image row
        rows = torch.where(cell >= 0, cell // n_w, -1)
        onehot = torch.nn.functional.one_hot(rows + 1, dim).float()[None].expand(heads, -1, -1)
        return 5 * onehot, 5 * onehot
    if kind == "position":  # logits grow with the query's row and the key's column: absolute position only
        rows, cols = torch.where(cell >= 0, cell // n_w + 1, 0), torch.where(cell >= 0, cell % n_w + 1, 0)
        q = torch.zeros(heads, T, dim)
        k = torch.zeros(heads, T, dim)
        q[..., 0], k[..., 0] = 3.0 * rows, cols.float()
        return q, k
    raise ValueError(kind)


def test_keys_equal_queries_make_self_pairs():
    stats = attention_stats(*planted("diagonal"), LAYOUT, layer=3, topk=20)
    assert stats.layer == 3 and stats.self_share == 1.0 and stats.other_share == 0.0
    assert stats.distinct_keys == 20 and torch.equal(stats.topk.query, stats.topk.key)
    assert stats.peak > 0.5


def test_row_only_logits_make_same_row_pairs():
    stats = attention_stats(*planted("row"), LAYOUT, layer=0, topk=50)
    assert stats.other_share == 0.0
    assert stats.same_row_share > 0.5
    assert torch.equal(stats.topk.query_cell[:, 0], stats.topk.key_cell[:, 0])
    total = stats.self_share + stats.same_position_share + stats.same_row_share + stats.other_share
    assert total == pytest.approx(1.0)


@pytest.mark.parametrize("topk", [1, 7, 50])
def test_streamed_topk_equals_dense_topk(monkeypatch, topk):
    import avggt.analysis.stats as cap

    monkeypatch.setattr(cap, "CHUNK_ELEMENTS", 300)  # force many chunks
    q, k = (torch.randn(2, LAYOUT.num_tokens, 8, generator=torch.Generator().manual_seed(s)) for s in (1, 2))
    stats = attention_stats(q, k, LAYOUT, 0, topk=topk, full=True)
    patch = torch.tensor([t for t in range(LAYOUT.num_tokens) if t % LAYOUT.tokens_per_frame >= LAYOUT.specials])
    dense = torch.softmax(q @ k.transpose(-1, -2) * 8**-0.5, -1).mean(0)[patch][:, patch]
    torch.testing.assert_close(stats.matrix, dense)
    values, flat = dense.reshape(-1).topk(topk)
    torch.testing.assert_close(stats.topk.value, values)
    assert set(zip(stats.topk.query.tolist(), stats.topk.key.tolist())) == {(i // len(patch), i % len(patch)) for i in flat.tolist()}
    rowwise = dense / dense.sum(-1, keepdim=True)
    assert stats.entropy == pytest.approx(-(rowwise * rowwise.log()).sum(-1).mean().item(), rel=1e-5)
    assert stats.peak == pytest.approx(dense.max().item())


def test_rotation_mapping_known_answer():
    layout = Layout(batch=1, frames=2, grid=(2, 3), specials=5)
    # frame 0: cell (0,0) -> (1,2) = index 5; frame 1: cell (1,1) = 6 + 4 -> (0,1) = 6 + 1
    assert rotate_back(torch.tensor([0, 5, 10, 7]), layout).tolist() == [5, 0, 7, 10]
    assert torch.equal(rotate_back(rotate_back(torch.arange(12), layout), layout), torch.arange(12))


def test_content_pairs_stay_and_positional_pairs_move_under_rotation():
    """Rotating the content permutes the tokens: content-driven pairs come back in place."""
    q, k = planted("diagonal")
    T, P = LAYOUT.num_tokens, LAYOUT.tokens_per_frame
    patch = torch.tensor([t for t in range(T) if t % P >= LAYOUT.specials])
    perm = torch.arange(T)
    perm[patch] = patch[rotate_back(torch.arange(len(patch)), LAYOUT)]
    original = attention_stats(q, k, LAYOUT, 0, topk=20).topk
    rotated = attention_stats(q[:, perm], k[:, perm], LAYOUT, 0, topk=20).topk
    assert stay_shares(original, rotated, LAYOUT) == (1.0, 1.0)

    # Position-only logits ignore the content, so the rotated run gives the same top-k; its
    # keys (all in the last column) map back to the first column: nothing stays.
    q_pos, k_pos = planted("position")
    positional = attention_stats(q_pos, k_pos, LAYOUT, 0, topk=20).topk
    assert (positional.key_cell[:, 1] == LAYOUT.grid[1] - 1).all()
    assert stay_shares(positional, positional, LAYOUT) == (0.0, 0.0)


def sensitive(family):
    torch.manual_seed(0)
    return make_sensitive(build(family)).requires_grad_(False)


@pytest.mark.parametrize("family,patched", [("vggt", False), ("vggt", True), ("pi3", True)])
def test_capture_leaves_outputs_unchanged(family, patched):
    model = sensitive(family)
    if patched:
        avggt.patch_model(model)
    images = random_images(1, 3, 70, 98)
    want = model(images)
    stats = capture(model, images, layers=[0, 5, 12], topk=10)
    got = model(images)
    assert [s.layer for s in stats] == [0, 5, 12]
    for key, value in want.items():
        if torch.is_tensor(value):
            assert torch.equal(got[key], value), key
    for s in stats:
        assert len(s.topk.key) == 10 and 0 < s.peak <= 1 and s.entropy > 0
        assert s.self_share + s.same_position_share + s.same_row_share + s.other_share == pytest.approx(1.0)


def test_capture_of_a_g2f_layer_uses_the_global_layout():
    """A layer patched to run per frame is analysed on the global q, k: the same as unpatched
    when nothing before it changed."""
    model, images = sensitive("vggt"), random_images(1, 3, 70, 98)
    before = capture(model, images, layers=[0], topk=10, full=True)[0]
    avggt.patch_model(model, sigma=1, t_early=1)
    after = capture(model, images, layers=[0], topk=10, full=True)[0]
    torch.testing.assert_close(after.matrix, before.matrix)


def test_capture_errors():
    model = sensitive("vggt")
    with pytest.raises(ValueError, match="layers must be global layer indices in 0..23"):
        capture(model, random_images(1, 2, 56, 56), layers=[24])
    with pytest.raises(ValueError, match="images must be one scene"):
        capture(model, random_images(2, 2, 56, 56))


def make_stats(shares):
    stats = []
    for g, other in enumerate(shares):
        s = attention_stats(*planted("diagonal"), LAYOUT, layer=g, topk=20)
        s.other_share, s.self_share, s.same_row_share, s.same_position_share = other, 1 - other, 0.0, 0.0
        stats.append(s)
    return stats


def test_suggest_schedule_rule():
    plan = suggest_schedule(make_stats([0.1, 0.2, 0.1, 0.8, 0.9, 0.7, 0.2, 0.1]))
    assert (plan["t_early"], plan["t_end"]) == (3, 5)
    assert any(r.startswith("t_early = 3") for r in plan["reasons"]) and len(plan["reasons"]) == 8 + 2
    assert suggest_schedule(make_stats([0.1, 0.9, 0.9]))["t_end"] is None
    hubs = make_stats([0.1, 0.9])
    hubs[1].distinct_keys = 1
    assert suggest_schedule(hubs)["t_early"] == 2


def test_parse_sweep():
    assert parse_sweep("t_early=0..3") == ("t_early", [0, 1, 2, 3])
    assert parse_sweep("sigma=1,2,4") == ("sigma", [1, 2, 4])
    assert parse_sweep("diagonal=true,false") == ("diagonal", [True, False])
    with pytest.raises(ValueError, match="a sweep looks like"):
        parse_sweep("t_early")


@pytest.mark.slow
def test_sweep_rows_deviation_grows_with_sigma():
    model = sensitive("vggt")
    rows = sweep(model, random_images(1, 3, 70, 98)[0], param="sigma", values=[1, 4, 9])
    assert [r["config"] for r in rows] == ["original", "sigma=1", "sigma=4", "sigma=9"]
    assert rows[1]["points_rel"] < rows[3]["points_rel"] and rows[3]["GFLOPs"] < rows[1]["GFLOPs"]
    assert not avggt.is_patched(model)


def test_plots_write_pngs_of_the_expected_size(tmp_path):
    model, images = sensitive("vggt"), random_images(1, 2, 56, 70)
    stats = capture(model, images, topk=10, full=True)
    plan = suggest_schedule(stats)
    curves = plot_layer_curves(stats, tmp_path / "curves.png", plan["t_early"], plan["t_end"])
    layer = plot_layer_attention(stats[10], images, tmp_path / "layer.png")
    for path, size in ((curves, (1200, 400)), (layer, (1400, 400))):
        with Image.open(path) as im:
            assert im.size == size and path.stat().st_size > 5000


@pytest.mark.slow
def test_analyze_cli_end_to_end(tmp_path, capsys):
    import json

    import numpy as np
    from safetensors.torch import save_file

    from avggt.cli import main

    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        Image.fromarray((rng.random((40, 60, 3)) * 255).astype("uint8")).save(folder / f"{i}.png")
    torch.manual_seed(0)
    save_file(make_sensitive(build("vggt")).state_dict(), tmp_path / "w.safetensors")
    rc = main(["analyze", "--model", "vggt", "--model-class", "avggt.testing:VGGT", "--weights", str(tmp_path / "w.safetensors"),
               "--images", str(folder), "--width", "56", "--layers", "0", "9", "12", "--topk", "10", "--rotation",
               "--sweep", "t_early=0..1", "--plots", str(tmp_path / "plots"), "--out", str(tmp_path / "a.json")])
    assert rc == 0
    report = json.loads((tmp_path / "a.json").read_text())
    assert [row["layer"] for row in report["layers"]] == [0, 9, 12]
    assert {"t_early", "t_end", "reasons"} <= set(report["suggestion"])
    assert [r["layer"] for r in report["rotation"]] == [0, 9, 12]
    assert [r["config"] for r in report["sweep_t_early"]] == ["original", "t_early=0", "t_early=1"]
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "layer_00.png", "layer_09.png", "layer_12.png", "layers.png", "sweep_t_early.png"]
    assert "suggest" not in capsys.readouterr().err


@pytest.mark.parametrize("family", ["vggt", "pi3"])
def test_capture_under_a_chunked_mode_sees_every_layer_whole(family):
    """The chunked modes compute a layer in pieces, but a layer with a hook runs whole, so
    capture analyses the same layers on the same q, k as under "all" (no SGA layer dropped,
    no one-frame chunk read as the scene)."""
    model, images = sensitive(family), random_images(1, 3, 70, 98)
    avggt.patch_model(model, sigma=4, t_early=2, memory="all")
    want = capture(model, images, layers=[0, 3, 5], topk=10, full=True)
    avggt.patch_model(model, sigma=4, t_early=2, memory="chunked", chunk_tokens=64, chunk_frames=1)
    got = capture(model, images, layers=[0, 3, 5], topk=10, full=True)
    assert [s.layer for s in got] == [0, 3, 5]
    for a, b in zip(got, want):
        torch.testing.assert_close(a.matrix, b.matrix, rtol=1e-5, atol=1e-6)
