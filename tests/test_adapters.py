"""Family detection and the family-specific parts: global block order, trimmed intermediates."""

import warnings

import pytest
import torch

import avggt
from avggt.adapters.pi3.adapter import Pi3Adapter
from avggt.adapters.registry import detect
from avggt.adapters.vggt.adapter import VGGTAdapter
from avggt.testing import build, make_sensitive, random_images


@pytest.mark.parametrize("family,adapter,name", [
    ("vggt", VGGTAdapter, "vggt"), ("vggt_aggregator", VGGTAdapter, "vggt"),
    ("pi3", Pi3Adapter, "pi3"), ("pi3x", Pi3Adapter, "pi3x"),
])
def test_detection_by_structure(family, adapter, name):
    found = detect(build(family))
    assert isinstance(found, adapter) and found.family_of() == name


def test_global_blocks_in_depth_order():
    vggt, pi3 = build("vggt"), build("pi3")
    assert detect(vggt).global_blocks() == list(vggt.aggregator.global_blocks)
    assert detect(pi3).global_blocks() == [pi3.decoder[i] for i in range(1, 36, 2)]


@pytest.mark.parametrize("family", ["vggt", "pi3"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_layout_sized_rope_rotates_as_the_modules_own_forward_bit_for_bit(family, dtype):
    """In a patched forward the RoPE module computes its own rotation (rotate_2d, the halves'
    tables side by side): every call's output equals upstream's forward on the same
    tokens and positions exactly."""
    torch.manual_seed(0)
    model = avggt.patch_model(build(family).to(dtype), sigma=4)
    rope = model.aggregator.rope if family == "vggt" else model.rope
    calls = []

    def check(module, args, out):
        calls.append(torch.equal(out, module._avggt_parent.forward(module, *args)))

    handle = rope.register_forward_hook(check)
    try:
        with torch.no_grad():
            model(random_images(1, 3, 70, 98, dtype=dtype))
    finally:
        handle.remove()
    assert len(calls) >= 2 * 24 and all(calls)


def model_and_images():
    torch.manual_seed(0)
    return make_sensitive(build("vggt")).requires_grad_(False), random_images(1, 3, 70, 98)


def test_keep_intermediates_heads_keeps_only_what_the_heads_read():
    model, images = model_and_images()
    avggt.patch_model(model)
    full = model(images)
    tokens_all, _ = model.aggregator(images)
    avggt.patch_model(model, keep_intermediates="heads")
    trimmed = model(images)
    tokens, start = model.aggregator(images)
    assert start == 5 and len(tokens) == 24
    assert [i for i, t in enumerate(tokens) if t is not None] == [4, 11, 17, 23]
    for i in (4, 11, 17, 23):
        assert torch.equal(tokens[i], tokens_all[i])
    for key, value in full.items():
        if torch.is_tensor(value):
            assert torch.equal(trimmed[key], value), key


def test_keep_intermediates_on_a_bare_aggregator_keeps_the_dpt_layers_and_the_last():
    torch.manual_seed(0)
    agg = avggt.patch_model(build("vggt_aggregator"), keep_intermediates="heads")
    tokens, _ = agg(random_images(1, 2, 56, 56))
    assert [i for i, t in enumerate(tokens) if t is not None] == [4, 11, 17, 23]


def test_keep_intermediates_is_off_in_training():
    model, images = model_and_images()
    avggt.patch_model(model, keep_intermediates="heads")
    model.aggregator.train()
    with torch.no_grad(), pytest.warns(UserWarning, match="memory='heads' runs as 'all'"):
        tokens, _ = model.aggregator(images)
    assert all(t is not None for t in tokens)


def test_a_chunked_pi3_trains_as_upstreams_forward():
    """In training a chunked mode runs upstream's forward (no in-place writes, no pieces):
    the loss and every gradient equal those of "all"."""
    torch.manual_seed(0)
    pi3 = make_sensitive(build("pi3", head_depth=1)).double()
    x = random_images(1, 3, 70, 98, dtype=torch.float64)
    grads = {}
    for memory in ("all", "chunked"):
        avggt.patch_model(pi3, sigma=4, memory=memory, chunk_tokens=64, chunk_frames=1)
        pi3.train().zero_grad()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the chunked mode's fallback warning
            loss = pi3(x)["points"].square().mean()
        loss.backward()
        grads[memory] = (loss.detach(), {n: p.grad.clone() for n, p in pi3.named_parameters() if p.grad is not None})
    (want_loss, want), (loss, got) = grads["all"], grads["chunked"]
    assert torch.equal(loss, want_loss) and want.keys() == got.keys() and len(want) > 10
    assert all(torch.equal(got[n], want[n]) for n in want)


def test_keep_intermediates_value_is_checked():
    with pytest.raises(ValueError, match="keep_intermediates must be one of 'all', 'heads'"):
        avggt.patch_model(build("vggt"), keep_intermediates="some")


@pytest.mark.parametrize("outer_keep,inner_keep", [("heads", "all"), ("heads", "heads"), ("all", "heads")])
def test_a_patched_vggt_run_inside_another_ones_forward_leaves_both_as_they_are_alone(outer_keep, inner_keep):
    """The issue's scenario: a patched VGGT called from a forward pre-hook on another patched
    VGGT's patch_embed. Each model's trimmed forward owns its trunk input: neither runs its
    trunk on the other's tokens, and the outer one's survives the inner call."""
    torch.manual_seed(0)
    outer = avggt.patch_model(make_sensitive(build("vggt")).requires_grad_(False), memory=outer_keep)
    torch.manual_seed(1)
    inner = avggt.patch_model(make_sensitive(build("vggt")).requires_grad_(False), memory=inner_keep)
    images, inner_images = random_images(1, 3, 70, 98, seed=0), random_images(1, 3, 70, 98, seed=1)
    want, inner_want = outer(images)["depth"], inner(inner_images)["depth"]
    seen = []
    handle = outer.aggregator.patch_embed.register_forward_pre_hook(lambda m, args: seen.append(inner(inner_images)["depth"]))
    got = outer(images)["depth"]
    handle.remove()
    assert len(seen) == 1 and torch.equal(seen[0], inner_want)
    assert torch.equal(got, want)
