"""WorldMirror 2.0: the patched model against the dense float64 oracle (:mod:`oracle`) on the
stand-in and, where its source is on ``PYTHONPATH``, on upstream's class; its seven special
tokens (priors given or not), normalised RoPE with rotated specials, frame 0 kept whole,
refusals (sequence parallel, look-alikes)."""

import contextlib
import importlib
import sys
import types

import pytest
import torch

import avggt
from avggt.testing import build, make_sensitive, random_images
from avggt.testing.worldmirror import NormalizedRotaryPositionEmbedding2D
from oracle import assert_same_in_two_threads, kept_mask_loop, normalized_rope_by_hand, reference_model, rel, schedule, tensors_of, trunk_outputs

FP32_TOL = 1e-5
GRID = (3, 5)  # 42 x 70 images: a non-square grid that strides 2 do not divide
UPSTREAM = "hyworld2.worldrecon.hyworldmirror.models"


def stand_in(seed=0, **kwargs):
    torch.manual_seed(seed)
    return make_sensitive(build("worldmirror", **kwargs)).requires_grad_(False)


def views(batch=1, frames=3, priors=False, dtype=torch.float32, seed=0):
    """The views of one call and its ``cond_flags``: images, and with ``priors`` a world-to-camera
    pose, a depth map and intrinsics a frame, all flagged."""
    H, W = 14 * GRID[0], 14 * GRID[1]
    out = {"img": random_images(batch, frames, H, W, seed, dtype)}
    if not priors:
        return out, [0, 0, 0]
    gen = torch.Generator().manual_seed(seed + 1)
    poses = torch.eye(4, dtype=dtype).repeat(batch, frames, 1, 1)
    poses[..., :3, 3] = torch.randn(batch, frames, 3, generator=gen).to(dtype)
    K = torch.tensor([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]], dtype=dtype).repeat(batch, frames, 1, 1)
    K[..., 0, 0] += torch.rand(batch, frames, generator=gen).to(dtype) * 10
    depth = 1 + torch.rand(batch, frames, H, W, generator=gen).to(dtype)
    return {**out, "camera_poses": poses, "depthmap": depth, "camera_intrs": K}, [1, 1, 1]


def _whole(model, data, flags):
    """The trunk's outputs and the heads' of one call of the whole model."""
    captured = []
    handle = model.visual_geometry_transformer.register_forward_hook(lambda m, a, o: captured.append(o))
    try:
        heads = model(data, cond_flags=flags)
    finally:
        handle.remove()
    return tensors_of(captured), tensors_of(heads)


class _Trunk(torch.nn.Module):
    """A trunk called with fixed priors (the oracle hooks its blocks)."""

    def __init__(self, trunk, priors, flags):
        super().__init__()
        self.visual_geometry_transformer, self.priors, self.flags = trunk, priors, flags

    def forward(self, images):
        return self.visual_geometry_transformer(images, self.priors, cond_flags=self.flags)


def expected(model, inputs, sigma=4, t_early=9, t_end=None, keep_first_frame=True, specials=7, count=False, **flags):
    """The oracle's trunk and head outputs: global block ``g`` recomputed by hand (frame
    attention, or the dense SGA formula over the kept mask built token by token)."""
    frames = inputs[0]["img"].shape[1]
    keep = kept_mask_loop(frames, GRID, specials, avggt.sigma_to_strides(sigma), (0,) if keep_first_frame else ())
    if specials != 7:  # the kept mask of a patch that keeps only the first `specials` tokens of each frame
        keep = kept_mask_loop(frames, GRID, 7, avggt.sigma_to_strides(sigma), (0,) if keep_first_frame else ())
        per_frame = keep.view(frames, -1)
        per_frame[1 if keep_first_frame else 0 :, specials:7] = False
    with reference_model(model, schedule(24, t_early, t_end), frames, GRID, 7, keep, count=count, **flags):
        return _whole(model, *inputs)


CASES = [
    dict(batch=1, frames=3, priors=False, settings=dict()),
    dict(batch=2, frames=3, priors=True, settings=dict(sigma=(3, 2), keep_first_frame=False, mean_weight="count", t_end=20)),
    dict(batch=1, frames=1, priors=True, settings=dict(sigma=9, keep_first_frame=False, diagonal=False, t_early=1)),
    dict(batch=1, frames=4, priors=True, settings=dict(sigma=2, t_early=0, mean_weight="count")),
]


@pytest.mark.parametrize("case", range(len(CASES)))
def test_patched_stand_in_matches_the_dense_oracle(case):
    c = CASES[case]
    settings = dict(c["settings"])
    model = stand_in().double()
    inputs = views(c["batch"], c["frames"], c["priors"], torch.float64)
    oracle = {k: v for k, v in settings.items() if k != "mean_weight"}
    want_trunk, want_heads = expected(model, inputs, count=settings.get("mean_weight") == "count", **oracle)

    avggt.patch_model(model, backend="reference", **settings)
    assert avggt.adapters.detect(model).specials() == 7
    trunk, heads = _whole(model, *inputs)
    assert rel(trunk, want_trunk) < 1e-10 and rel(heads, want_heads) < 1e-10

    model.float()
    avggt.patch_model(model, backend="sdpa", **settings)
    trunk, heads = _whole(model, *views(c["batch"], c["frames"], c["priors"]))
    assert rel(trunk, want_trunk) < FP32_TOL and rel(heads, want_heads) < FP32_TOL


def test_the_tolerance_catches_every_term():
    """Each part of the rule moves the trunk's outputs far past the fp32 tolerance: the
    diagonal, the mean column (count weighting), frame 0 kept whole, the two prior tokens
    kept (a rule that kept only VGGT's five specials), and G2F."""
    model = stand_in().double()
    inputs = views(1, 3, True, torch.float64)
    want = expected(model, inputs, count=True)[0]
    for flip in (dict(diagonal=False), dict(mean=False), dict(mean_weight="single"), dict(keep_first_frame=False), dict(t_early=0)):
        avggt.patch_model(model, backend="sdpa", **{"mean_weight": "count", **flip})
        assert rel(_whole(model, *inputs)[0], want) > 10 * FP32_TOL, flip
    avggt.patch_model(model, backend="sdpa", mean_weight="count")
    assert rel(_whole(model, *inputs)[0], want) < FP32_TOL
    five = expected(avggt.unpatch_model(model), inputs, specials=5, count=True)[0]
    assert rel(five, want) > 10 * FP32_TOL


def test_g2f_alone_by_hand():
    model = stand_in().double()
    inputs = views(2, 3, True, torch.float64)
    with reference_model(model, ["frame"] * 3 + ["global"] * 21, 3, GRID, 7):
        want = _whole(model, *inputs)[0]
    avggt.patch_model(model, sigma=1, t_early=3)
    assert rel(_whole(model, *inputs)[0], want) < 1e-12


def test_sigma1_without_g2f_is_the_original_and_unpatching_restores_it():
    model = stand_in()
    inputs = views(2, 3, True)
    keys, classes = list(model.state_dict()), {n: type(m) for n, m in model.named_modules()}
    original = _whole(model, *inputs)
    avggt.patch_model(model, sigma=1, t_early=0)
    for a, b in zip(_whole(model, *inputs), original):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)
    avggt.patch_model(model, sigma=9)
    assert list(model.state_dict()) == keys and rel(_whole(model, *inputs)[0], original[0]) > 1e-3
    avggt.unpatch_model(model)
    assert {n: type(m) for n, m in model.named_modules()} == classes
    assert all(torch.equal(a, b) for a, b in zip(_whole(model, *inputs), original))


def test_priors_reach_the_trunk_as_tokens_and_patches():
    """Without priors the prior tokens are zeros at the trunk's input; given, the pose and ray
    tokens and the depth prior on the patches change the outputs."""
    model = stand_in()
    start = []
    model.visual_geometry_transformer.frame_blocks[0].register_forward_pre_hook(lambda m, a, k: start.append(a[0]), with_kwargs=True)
    plain, given = views(1, 2), views(1, 2, True)
    without, with_priors = _whole(model, *plain)[1], _whole(model, *given)[1]
    assert torch.equal(start[0][:, 5:7], torch.zeros_like(start[0][:, 5:7])) and start[1][:, 5:7].abs().min() > 0
    assert rel(with_priors, without) > 1e-3


def test_normalized_rope_rotates_the_specials_and_is_sized_from_the_layout():
    """The stand-in's RoPE is the formula written out per token (the special tokens at (0, 0)
    rotated); patched, it reads its grid from the call's layout, which a chunk of the
    positions (the chunked path's rows) would not show."""
    rope = NormalizedRotaryPositionEmbedding2D(8).double()
    gen = torch.Generator().manual_seed(0)
    tokens = torch.randn(2, 3, 7 + 15, 8, generator=gen, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(torch.arange(3), torch.arange(5), indexing="ij"), -1).reshape(15, 2) + 1
    pos = torch.cat([torch.zeros(7, 2, dtype=torch.long), grid]).expand(2, -1, -1)
    out = rope(tokens, pos)
    assert rel(out, normalized_rope_by_hand(tokens, pos)) < 1e-7  # its periods buffer is float32
    assert rel(out[:, :, :7], tokens[:, :, :7]) > 0.1  # specials rotated, not the identity
    model = avggt.patch_model(stand_in(), sigma=1, t_early=0)
    patched = model.visual_geometry_transformer.rope
    calls = []
    patched.register_forward_hook(lambda m, a, o: calls.append((a, o)))
    _whole(model, *views(1, 2))
    (q, p), o = calls[-1]
    assert torch.equal(o, type(patched)._avggt_parent.forward(patched, q, p))
    assert type(patched).__name__.startswith("AVGGTGridSizedRope")


@pytest.mark.parametrize("axis", [0, 1])
def test_a_rope_position_past_the_grid_is_a_clear_error_before_the_lookup(axis):
    """The grid-sized RoPE reads cell ``row * columns + column``: a column one past the grid
    read the next row's cell (a wrong rotation, no error), a row past it an IndexError (a CUDA
    device-side assert). Now either is a ValueError naming the patch grid and the table's
    cells, raised before any RoPE table is read (no attention with RoPE has returned)."""
    model = stand_in()
    trunk = model.visual_geometry_transformer
    getter = trunk.pos_getter
    shift = torch.tensor([1, 0] if axis == 0 else [0, 1])
    trunk.pos_getter = lambda *args: getter(*args) + shift  # every row (or column) one further: the last past the grid
    avggt.patch_model(model, sigma=4, t_early=1)
    returned = []
    for m in model.modules():
        if hasattr(m, "qkv") and getattr(m, "rope", None) is not None:
            m.register_forward_hook(lambda *_: returned.append(True))
    with torch.no_grad(), pytest.raises(ValueError, match=r"grid of 3 x 5 patches .* RoPE grid to 4 x 6 cells"):
        _whole(model, *views(1, 2))
    assert not returned


def test_two_threads_with_different_shapes_and_priors():
    model = avggt.patch_model(stand_in(), mean_weight="count")
    inputs = [views(1, 3, True, seed=1), views(2, 2, False, seed=2)]
    want = [_whole(model, *x)[1] for x in inputs]
    assert_same_in_two_threads(lambda x: tensors_of(model(x[0], cond_flags=x[1])), inputs, want)


# ---- refusals ---------------------------------------------------------------------------------

def test_sequence_parallel_is_refused_by_name():
    with pytest.raises(TypeError, match=r"looks like a worldmirror model but avggt refuses it: its blocks are DistBlock "
                                        r"\(built with sp_size > 1\): its trunk's Ulysses sequence parallel"):
        avggt.patch_model(build("worldmirror", sp_size=2))
    model = avggt.patch_model(stand_in())
    called = []
    model.visual_geometry_transformer.frame_blocks[0].register_forward_pre_hook(lambda m, a: called.append(1))
    with pytest.raises(ValueError, match=r"called with sp_size=2: .*frame-parallel\) instead"):
        model(views()[0], sp_size=2)
    assert not called


def test_a_trunk_without_aa_order_is_worldmirrors_or_refused_with_the_reason():
    """Before, VGGT's adapter took WorldMirror's trunk (frame_blocks, global_blocks, no
    aa_order) and its first forward failed on 'aa_order'; now it is WorldMirror's, and a
    VGGT aggregator without aa_order is refused naming what it lacks."""
    trunk = avggt.patch_model(build("worldmirror_trunk"))
    assert avggt.patch.patched_adapter(trunk).family_of() == "worldmirror"
    trunk(random_images(1, 2, 28, 42))
    agg = build("vggt_aggregator")
    del agg.aa_order
    with pytest.raises(TypeError, match=r"Aggregator looks like a worldmirror model but avggt refuses it: its Aggregator has "
                                        r"frame_blocks and global_blocks but no aa_order, .* it lacks cam_token, reg_token, intermediate_idxs"):
        avggt.patch_model(agg)
    assert not avggt.is_patched(agg)


def test_memory_modes_and_the_whole_model_frame_parallel_are_refused_with_the_reason():
    model = stand_in()
    avggt.patch_model(model, memory="heads")
    with pytest.raises(ValueError, match=r"memory='chunked' is not supported for family 'worldmirror'.*supported: 'all', 'heads'"):
        avggt.patch_model(model, memory="chunked")
    assert "takes a dict of views" in avggt.adapters.detect(model).frame_parallel_refusal()
    assert avggt.adapters.detect(model.visual_geometry_transformer).frame_parallel_refusal() is None


def test_heads_mode_is_upstreams_own_trunk_and_predict_converts_its_outputs():
    model = stand_in()
    images = views(1, 3)[0]["img"][0]
    want = avggt.inference.predict(avggt.patch_model(model), "worldmirror", images)
    got = avggt.inference.predict(model, "worldmirror", images, memory="heads")
    assert set(got) >= {"extrinsic", "camera_to_world", "intrinsic", "depth", "points", "conf", "normals"}
    assert all(torch.equal(got[k], want[k]) for k in want)
    torch.testing.assert_close(got["camera_to_world"] @ torch.cat([got["extrinsic"], torch.tensor([[[0, 0, 0, 1.0]]]).expand(3, 1, 4)], 1),
                               torch.eye(4).expand(3, 4, 4), atol=1e-4, rtol=0)


# ---- upstream's class, where its source is on PYTHONPATH ----------------------------------------

@contextlib.contextmanager
def _cpu_imports():
    """Test-only stand-ins for ``flash_attn`` and ``gsplat`` while upstream's modules import
    (it imports both at load, with no fallback): never called in float32 / float64, where
    its attention runs SDPA; removed again after, so nothing else sees them."""
    def unavailable(*args, **kwargs):
        raise RuntimeError("flash_attn / gsplat stand-in: not available in this test")

    names = {"flash_attn": {}, "flash_attn.flash_attn_interface": {"flash_attn_func": unavailable},
             "gsplat": {}, "gsplat.rendering": {"rasterization": unavailable},
             "gsplat.strategy": {"DefaultStrategy": type("DefaultStrategy", (), {})}}
    added = [n for n in names if n not in sys.modules]
    for name in added:
        sys.modules[name] = types.SimpleNamespace(**names[name])
    try:
        yield
    finally:
        for name in added:
            del sys.modules[name]


def real_trunk(seed=0, normalized_rope=True):
    """Upstream's ``VisualGeometryTransformer`` as WorldMirror builds it (normalised RoPE, priors
    enabled; or with its VGGT-style RoPE), narrow, with a conv patch embedding, random weights."""
    if importlib.util.find_spec("hyworld2") is None:
        pytest.skip("HY-World-2.0's source is not on PYTHONPATH (no package on the index)")
    with _cpu_imports():
        module = importlib.import_module(f"{UPSTREAM}.models.visual_transformer")
    torch.manual_seed(seed)
    trunk = module.VisualGeometryTransformer(embed_dim=64, depth=24, num_heads=4, patch_embed="conv", normalized_rope=normalized_rope,
                                             enable_cond=True, init_values=0.5)
    return make_sensitive(trunk).eval().requires_grad_(False)


def real_priors(batch, frames, dtype):
    data, _ = views(batch, frames, True, dtype)
    H, W = data["img"].shape[-2:]
    K = data["camera_intrs"]
    rays = torch.stack([K[..., 0, 0] / W, K[..., 1, 1] / H, K[..., 0, 2] / W, K[..., 1, 2] / H], dim=-1)
    poses = torch.cat([data["camera_poses"][..., :3, 3], torch.tensor([0, 0, 0, 1.0], dtype=dtype).expand(batch, frames, 4)], -1)
    return data["img"], (data["depthmap"], rays, poses)


@pytest.mark.parametrize("settings", [dict(sigma=4, flags=[0, 0, 0]),
                                      dict(sigma=(3, 2), keep_first_frame=False, t_end=20, mean_weight="count", flags=[1, 1, 1])])
def test_real_trunk_matches_the_dense_oracle_with_and_without_priors(settings):
    """Batch 2, 3 frames, a 3 x 5 grid; without priors (zero prior tokens) and with all three."""
    trunk = real_trunk().double()
    settings = dict(settings)
    flags = settings.pop("flags")
    keep_first = settings.get("keep_first_frame", True)
    keep = kept_mask_loop(3, GRID, 7, avggt.sigma_to_strides(settings["sigma"]), (0,) if keep_first else ())
    images, priors = real_priors(2, 3, torch.float64)
    model = _Trunk(trunk, priors, flags)
    with torch.no_grad():
        avggt.unpatch_model(trunk)
        original = trunk_outputs(model, images)[0]
        avggt.patch_model(trunk, sigma=1, t_early=0)
        assert torch.equal(trunk_outputs(model, images)[0], original)
        avggt.unpatch_model(trunk)
        oracle = dict(t_end=settings.get("t_end"), count=settings.get("mean_weight") == "count")
        with reference_model(trunk, schedule(24, 9, oracle["t_end"]), 3, GRID, 7, keep, count=oracle["count"]):
            want = trunk_outputs(model, images)[0]
        avggt.patch_model(trunk, backend="reference", **settings)
        assert rel(trunk_outputs(model, images)[0], want) < 1e-10, flags
        trunk.float()
        model.priors = real_priors(2, 3, torch.float32)[1]
        avggt.patch_model(trunk, backend="sdpa", **settings)
        assert rel(trunk_outputs(model, images.float())[0], want) < FP32_TOL, flags
    assert rel(want, original) > 1e-3
    avggt.unpatch_model(trunk)


def test_real_trunk_with_its_vggt_style_rope_matches_the_oracle():
    trunk = real_trunk(normalized_rope=False).double()
    images, priors = real_priors(1, 3, torch.float64)
    model = _Trunk(trunk, priors, [1, 1, 1])
    keep = kept_mask_loop(3, GRID, 7, (2, 2), (0,))
    with torch.no_grad():
        with reference_model(trunk, schedule(24, 9), 3, GRID, 7, keep):
            want = trunk_outputs(model, images)[0]
        avggt.patch_model(trunk, backend="reference")
        assert type(trunk.rope).__name__.startswith("AVGGTLayoutSizedRope")
        assert rel(trunk_outputs(model, images)[0], want) < 1e-10


def test_real_trunk_rope_is_the_formula_and_its_sequence_parallel_blocks_are_refused():
    trunk = real_trunk()
    tokens = torch.randn(1, 4, 7 + 15, 16, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(torch.arange(3), torch.arange(5), indexing="ij"), -1).reshape(15, 2) + 1
    pos = torch.cat([torch.zeros(7, 2, dtype=torch.long), grid])[None]
    # its periods buffer is computed in float32, so it is the float64 formula to about 1e-8
    assert rel(trunk.rope.double()(tokens, pos), normalized_rope_by_hand(tokens, pos)) < 1e-7
    with _cpu_imports():
        block = importlib.import_module(f"{UPSTREAM}.layers.block")
    trunk.global_blocks[0].__class__ = block.DistBlock
    with pytest.raises(TypeError, match="its blocks are DistBlock"):
        avggt.patch_model(trunk)


# ---- frame-parallel: the trunk split over two processes ---------------------------------------

def _trunk_for_shards():
    torch.manual_seed(0)
    return avggt.patch_model(make_sensitive(build("worldmirror_trunk")).requires_grad_(False), mean_weight="count")


def _shard_worker(rank, world, init, out_dir):
    import datetime

    torch.distributed.init_process_group("gloo", init_method=init, rank=rank, world_size=world, timeout=datetime.timedelta(seconds=60))
    try:
        stats = avggt.distributed.CommStats()
        with torch.no_grad():
            out = avggt.distributed.run(_trunk_for_shards(), views(1, 5)[0]["img"], stats=stats)
        try:
            avggt.distributed.run(_trunk_for_shards(), views(1, 5)[0]["img"], priors=real_priors(1, 5, torch.float32)[1])
        except ValueError as err:
            refused = str(err)
        if rank == 0:
            torch.save((torch.stack(out[0]), stats.total("kept keys and values"), refused), f"{out_dir}/rank0.pt")
    finally:
        torch.distributed.destroy_process_group()


@pytest.mark.slow
def test_two_processes_run_the_trunk_as_one_and_send_the_kept_keys(tmp_path):
    """Shards [3, 2]: the outputs of one process; rank 0 receives rank 1's kept keys and values
    (frames 3 and 4: 7 specials + 2 x 3 kept patches each, float32) at each of the 15 SGA
    layers, the figure docs/families.md's comparison with Ulysses counts; priors, given per
    frame and normalised over the scene, refused by name."""
    import torch.multiprocessing as mp

    mp.start_processes(_shard_worker, args=(2, f"file://{tmp_path}/init", str(tmp_path)), nprocs=2, start_method="spawn")
    got, received, refused = torch.load(tmp_path / "rank0.pt")
    with torch.no_grad():
        want = torch.stack(_trunk_for_shards()(views(1, 5)[0]["img"])[0])
    assert rel(got, want) < FP32_TOL
    assert received == 15 * 2 * 2 * 2 * (7 + 2 * 3) * 16 * 4  # layers, k and v, heads, frames, kept a frame, head_dim, float32
    assert "cannot run frame-parallel with priors" in refused


@pytest.mark.slow
def test_patched_compiles_to_one_graph_where_upstreams_rope_breaks():
    """Unpatched, the normalised RoPE's positions.max().item() breaks the graph; patched (its
    grid from the layout), the whole model, heads included, is one graph, in both memory modes."""
    from test_compile import explain, graphs_and_breaks

    model = stand_in()
    inputs = views(1, 2, True)
    call = lambda data: model(data[0], cond_flags=data[1])  # noqa: E731
    assert explain(call, inputs).graph_break_count > 0
    for settings in (dict(), dict(memory="heads", sigma=1, t_early=0)):
        avggt.patch_model(model, **settings)
        assert graphs_and_breaks(call, inputs) == (1, 0), settings
