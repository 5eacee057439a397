"""The newer families, VGGT-Omega, Depth Anything 3 and MapAnything, with the guarantees the
VGGT and pi3 adapters have: the patched model against a model-level reference through
hooks, sigma 1 without G2F equal to the original, exact unpatching, refusals, threads."""

import pytest
import torch

import avggt
from avggt.testing import build, make_sensitive, random_images
from oracle import assert_same_in_two_threads, global_blocks_of, kept_mask_loop, reference_model, rel, schedule, tensors_of, trunk_outputs

FP32_TOL = 1e-5


def scene(family, frames=3, batch=1, size=None, seed=0, dtype=torch.float32):
    """The inputs of one call of ``family``'s stand-in, and the layout its global layers see."""
    if family == "vggt_omega":
        H, W = size or (48, 80)  # a 3 x 5 grid of 16-pixel patches
        return random_images(batch, frames, H, W, seed, dtype), dict(grid=(H // 16, W // 16), specials=17)
    H, W = size or (42, 70)  # 3 x 5 patches of 14
    images = random_images(batch, frames, H, W, seed, dtype)
    if family == "da3":
        return images, dict(grid=(H // 14, W // 14), specials=1)
    views = [{"img": images[:, v]} for v in range(frames)]
    return views, dict(grid=(H // 14, W // 14), specials=1, specials_last=True, extra=1)


def make(family, seed=0):
    torch.manual_seed(seed)
    return make_sensitive(build(family)).requires_grad_(False)


NUM_GLOBAL = {"vggt_omega": 19, "da3": 4, "mapanything": 8}
T_EARLY = {"vggt_omega": 7, "da3": 2, "mapanything": 3}  # round(9 / 24 x NUM_GLOBAL), half up


def expected(model, family, inputs, frames, sigma=4, t_early=None, t_end=None, keep_first_frame=True, count=False, **flags):
    """Trunk and head outputs of the hand-computed AVGGT model."""
    layout = scene(family)[1]
    strides = avggt.sigma_to_strides(sigma)
    grid, specials = layout["grid"], layout["specials"]
    keep = kept_mask_loop(frames, grid, specials, strides, (0,) if keep_first_frame else (),
                          specials_last=layout.get("specials_last", False), extra=layout.get("extra", 0))
    modes = schedule(NUM_GLOBAL[family], T_EARLY[family] if t_early is None else t_early, t_end)
    with reference_model(model, modes, frames, grid, specials, keep, count=count, **flags):
        return trunk_outputs(model, inputs)


FAMILIES = ["vggt_omega", "da3", "mapanything"]
CASES = [dict(), dict(sigma=(3, 2), keep_first_frame=False, count=True, t_end=2), dict(sigma=9, diagonal=False, t_early=1)]


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("case", range(len(CASES)))
def test_patched_model_matches_model_level_reference(family, case):
    kwargs = dict(CASES[case])
    model = make(family).double()
    inputs, _ = scene(family, dtype=torch.float64)
    want_trunk, want_heads = expected(model, family, inputs, 3, **kwargs)
    count = kwargs.pop("count", False)
    settings = dict(kwargs, mean_weight="count" if count else "single")

    avggt.patch_model(model, backend="reference", **settings)
    assert avggt.patch_config(model).t_early == kwargs.get("t_early", T_EARLY[family])
    trunk, heads = trunk_outputs(model, inputs)
    assert rel(trunk, want_trunk) < 1e-10 and rel(heads, want_heads) < 1e-10

    model.float()
    avggt.patch_model(model, backend="sdpa", **settings)
    trunk, heads = trunk_outputs(model, scene(family)[0])
    assert rel(trunk, want_trunk) < FP32_TOL and rel(heads, want_heads) < FP32_TOL


@pytest.mark.parametrize("family", FAMILIES)
def test_the_tolerance_catches_every_term(family):
    model = make(family).double()
    inputs, _ = scene(family, dtype=torch.float64)
    want, _ = expected(model, family, inputs, 3, count=True)
    for flip in (dict(diagonal=False), dict(mean=False), dict(mean_weight="single"), dict(keep_first_frame=False)):
        avggt.patch_model(model, backend="sdpa", **{"mean_weight": "count", **flip})
        assert rel(trunk_outputs(model, inputs)[0], want) > 10 * FP32_TOL, flip


@pytest.mark.parametrize("family", FAMILIES)
def test_g2m_and_g2f_alone_by_hand(family):
    """Converted layers without SGA: G2M's mean value, and G2F's per-frame layout (the scene
    tokens passing by, as in the family's own per-frame layers), early and late."""
    model = make(family).double()
    inputs, layout = scene(family, dtype=torch.float64)
    n = NUM_GLOBAL[family]
    for settings, modes in [
        (dict(sigma=1, t_early=2, early="mean"), ["mean"] * 2 + ["global"] * (n - 2)),
        (dict(sigma=1, t_early=1, t_end=n - 2), ["frame"] + ["global"] * (n - 2) + ["frame"]),
    ]:
        avggt.unpatch_model(model)
        with reference_model(model, modes, 3, layout["grid"], layout["specials"]):
            want = trunk_outputs(model, inputs)[0]
        avggt.patch_model(model, **settings)
        assert rel(trunk_outputs(model, inputs)[0], want) < 1e-12, settings


@pytest.mark.parametrize("family", FAMILIES)
def test_sigma1_without_g2f_is_the_original_model(family):
    model = make(family)
    inputs, _ = scene(family, batch=2)
    original = trunk_outputs(model, inputs)
    avggt.patch_model(model, sigma=1, t_early=0)
    for a, b in zip(trunk_outputs(model, inputs), original):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("family", FAMILIES)
def test_unpatch_restores_exactly_and_weights_never_change(family):
    model = make(family)
    inputs, _ = scene(family)
    keys, params = list(model.state_dict()), dict(model.named_parameters())
    classes = {name: type(m) for name, m in model.named_modules()}
    original = trunk_outputs(model, inputs)
    avggt.patch_model(model, sigma=9)
    assert list(model.state_dict()) == keys and all(p is params[n] for n, p in model.named_parameters())
    assert rel(trunk_outputs(model, inputs)[0], original[0]) > 1e-3
    avggt.unpatch_model(model)
    assert {name: type(m) for name, m in model.named_modules()} == classes
    assert not any(k.startswith("_avggt") for m in model.modules() for k in vars(m))
    for a, b in zip(trunk_outputs(model, inputs), original):
        assert torch.equal(a, b)


@pytest.mark.parametrize("family", FAMILIES)
def test_two_threads_with_different_shapes(family):
    model = avggt.patch_model(make(family), mean_weight="count")
    inputs = [scene(family, frames=3, seed=1)[0], scene(family, frames=2, batch=2, size=(32, 48) if family == "vggt_omega" else (28, 56), seed=2)[0]]
    want = [trunk_outputs(model, x)[1] for x in inputs]
    assert_same_in_two_threads(lambda x: tensors_of(model(x)), inputs, want)


# ---- family specifics ------------------------------------------------------------------------

def test_vggt_omega_register_layers_are_left_alone_and_bias_masks_matter():
    from avggt.testing.vggt_omega import VGGTOmega

    assert not torch.isfinite(VGGTOmega()(random_images(1, 2, 32, 32))["depth"]).all()  # upstream's NaN bias masks
    model = avggt.patch_model(make("vggt_omega"), t_early=2)
    agg = model.aggregator
    kinds = {t: {type(b.attn).__name__ for b, k in zip(agg.inter_frame_blocks, agg.inter_frame_attention_types) if k == t}
             for t in ("register", "global")}
    assert kinds["register"] == {"AVGGTCrossFrameAttention_SelfAttention"}  # only the frame-parallel gather, inert in one process
    assert kinds["global"] == {"SelfAttention", "AVGGTSubsampledAttention_SelfAttention"}  # G2F swaps the block, not its attention
    assert len(avggt.adapters.detect(model).global_blocks()) == 19


def test_vggt_omega_image_size_must_fit_its_16_pixel_patches():
    model = avggt.patch_model(make("vggt_omega"))
    with pytest.raises(ValueError, match="image size 42x70 is not a multiple of the patch size 16"):
        model(random_images(1, 2, 42, 70))


def test_da3_reference_view_is_frame_0_of_the_global_layers():
    """With 3 views or more upstream moves the reference view to the front first, and the
    frame kept whole is that view wherever it stood in the input: choosing view 2 as
    reference ("middle" of 4) equals putting view 2 first and choosing the first."""
    model = make("da3")
    images, _ = scene("da3", frames=4)
    order, back = [2, 0, 1, 3], [1, 2, 0, 3]
    avggt.patch_model(model, keep_first_frame=True, mean_weight="count")
    middle = model(images, ref_view_strategy="middle")["depth"]
    moved = model(images[:, order], ref_view_strategy="first")["depth"][:, back]
    assert rel(moved, middle) < FP32_TOL
    avggt.patch_model(model, keep_first_frame=False, mean_weight="count")
    assert rel(model(images, ref_view_strategy="middle")["depth"], middle) > 1e-4  # the whole frame matters


@pytest.mark.parametrize("family", ["da3", "mapanything"])
def test_masks_and_positions_these_layers_never_see_are_refused(family):
    model = avggt.patch_model(make(family))
    inputs, _ = scene(family)
    block = global_blocks_of(model)[-1]
    extra = dict(attn_mask=torch.zeros(1)) if family == "da3" else dict(xpos=torch.zeros(1))
    block.attn.register_forward_pre_hook(lambda m, args, kwargs: (args[:1], {**kwargs, **extra}), with_kwargs=True)
    message = "attn_mask=Tensor, which it does not implement" if family == "da3" else "received positions"
    with pytest.raises(ValueError, match=message):
        model(inputs)


def test_mapanything_layers_using_entropy_scaling_are_refused():
    model = make("mapanything")
    model.info_sharing.self_attention_blocks[2].attn.use_entropy_scaling = True
    with pytest.raises(TypeError, match="global layer 1 uses use_entropy_scaling"):
        avggt.patch_model(model)
