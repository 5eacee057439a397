"""Never a silent wrong result: arguments a patched layer does not implement are refused by
name, and models that only look like a supported family are refused with the reason."""

import pytest
import torch
import torch.nn.functional as F

import avggt
from avggt.testing import build, make_sensitive, random_images
from avggt.testing.vggt import Aggregator, Attention, Block

SIZE = (70, 98)


class CausalAttention(Attention):
    def forward(self, x, pos=None, attn_mask=None):
        B, N, _ = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k = self.rope(self.q_norm(q), pos), self.rope(self.k_norm(k), pos)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        return self.proj(out.transpose(1, 2).reshape(B, N, -1))


class CausalBlock(Block):
    def __init__(self, dim, num_heads, rope):
        super().__init__(dim, num_heads, init_values=0.5, rope=rope)
        self.attn = CausalAttention(dim, num_heads, rope)

    def forward(self, x, pos=None, attn_mask=None):
        return self._run(x, pos=pos, attn_mask=attn_mask)


class CausalAggregator(Aggregator):
    """A StreamVGGT-like offline aggregator written here: every frame attends, in the
    global layers, only to itself and the frames before it (a block-causal mask)."""

    def __init__(self):
        super().__init__(init_values=0.5)
        self.global_blocks = torch.nn.ModuleList(CausalBlock(32, 2, self.rope) for _ in range(24))

    def forward(self, images):
        B, S, _, H, W = images.shape
        P = self.patch_start_idx + (H // 14) * (W // 14)
        frame = torch.arange(S * P) // P
        mask = frame[:, None] >= frame[None, :]
        x = ((images - self._resnet_mean) / self._resnet_std).reshape(B * S, 3, H, W)
        from avggt.testing.layers import per_frame
        from avggt.testing.layers import special_positions

        tokens = torch.cat([per_frame(self.camera_token, B, S), per_frame(self.register_token, B, S), self.patch_embed(x)], 1)
        pos = special_positions(self.position_getter(B * S, H // 14, W // 14, images.device), self.patch_start_idx)
        outputs = []
        for frame_block, global_block in zip(self.frame_blocks, self.global_blocks):
            tokens = frame_block(tokens.reshape(B * S, P, -1), pos=pos)
            local = tokens.reshape(B, S, P, -1)
            tokens = global_block(tokens.reshape(B, S * P, -1), pos=pos.reshape(B, S * P, 2), attn_mask=mask)
            outputs.append(torch.cat([local, tokens.reshape(B, S, P, -1)], -1))
        return outputs, self.patch_start_idx


class StreamingBlock(Block):
    def forward(self, x, pos=None, past_key_values=None, use_cache=False):
        return super().forward(x, pos=pos)


def test_a_causal_lookalike_is_refused_with_the_reason():
    torch.manual_seed(0)
    agg = CausalAggregator().eval()
    images = random_images(1, 3, *SIZE)
    before = agg(images)[0][-1]
    with pytest.raises(TypeError, match=r"looks like a vggt model but avggt refuses it: the forward of its global block 0 "
                                        r"\(CausalBlock\) takes attn_mask, which avggt's patched layers do not implement"):
        avggt.patch_model(agg, sigma=1, t_early=0)
    assert not avggt.is_patched(agg)
    assert torch.equal(agg(images)[0][-1], before)


def test_a_streaming_lookalike_is_refused():
    agg = build("vggt_aggregator")
    for i, old in enumerate(agg.global_blocks):
        block = StreamingBlock(32, 2, rope=agg.rope)
        block.load_state_dict(old.state_dict())
        agg.global_blocks[i] = block
    with pytest.raises(TypeError, match="takes past_key_values, use_cache"):
        avggt.patch_model(agg)


def test_a_streamvggt_module_is_refused_by_its_path():
    streamvggt_class = type("Aggregator", (Aggregator,), {"__module__": "streamvggt.models.aggregator"})
    with pytest.raises(TypeError, match="comes from streamvggt.models.aggregator: StreamVGGT's global layers are causal"):
        avggt.patch_model(streamvggt_class())


def _inject(module, **extra):
    """Make every call of ``module`` carry ``extra`` keyword arguments."""
    return module.register_forward_pre_hook(lambda m, args, kwargs: (args, {**kwargs, **extra}), with_kwargs=True)


# (family, patch settings, global layer, what is patched there)
PATCHED_FORWARDS = [
    ("vggt", dict(t_early=2), 0, "block", "frame attention \\(G2F\\)"),
    ("vggt", dict(t_early=2, early="mean"), 1, "attn", "mean attention \\(G2M\\)"),
    ("vggt", dict(t_early=2), 5, "attn", "subsampled global attention \\(SGA\\)"),
    ("pi3", dict(t_early=2), 1, "block", "frame attention \\(G2F\\)"),
    ("pi3", dict(t_early=2, early="mean"), 0, "attn", "mean attention \\(G2M\\)"),
    ("pi3x", dict(t_early=2), 9, "attn", "subsampled global attention \\(SGA\\)"),
]


@pytest.mark.parametrize("family,settings,g,where,label", PATCHED_FORWARDS)
@pytest.mark.parametrize("argument", ["attn_mask", "past_key_values"])
def test_every_patched_forward_refuses_an_argument_it_does_not_implement(family, settings, g, where, label, argument):
    model = avggt.patch_model(make_sensitive(build(family)), **settings)
    block = avggt.adapters.detect(model).global_blocks()[g]
    _inject(block if where == "block" else block.attn, **{argument: torch.ones(1)})
    with pytest.raises(ValueError, match=rf"global layer {g} \(.*\), patched as {label}, received the argument '{argument}', "
                                         r"which it does not implement"):
        model(random_images(1, 2, *SIZE))


@pytest.mark.parametrize("settings,g", [(dict(t_early=2), 5), (dict(t_early=2, early="mean"), 0)])
def test_pi3_attention_takes_attn_bias_only_as_none(settings, g):
    model = avggt.patch_model(make_sensitive(build("pi3")), **settings)
    images = random_images(1, 2, *SIZE)
    attn = avggt.adapters.detect(model).global_blocks()[g].attn
    handle = _inject(attn, attn_bias=None)
    model(images)  # None is what upstream passes: accepted
    handle.remove()
    _inject(attn, attn_bias=torch.zeros(1))
    with pytest.raises(ValueError, match=rf"global layer {g} \(decoder\.{2 * g + 1}\.attn\).*received attn_bias=Tensor, which it does not implement \(only attn_bias=None\)"):
        model(images)


def test_extra_positional_arguments_are_refused():
    model = avggt.patch_model(build("vggt"), t_early=1)
    block = model.aggregator.global_blocks[0]
    block.register_forward_pre_hook(lambda m, args, kwargs: ((*args, kwargs["pos"], torch.ones(1)), {}), with_kwargs=True)
    with pytest.raises(TypeError, match=r"global layer 0 .* received 2 positional arguments after x; it takes \(x, pos\)"):
        model(random_images(1, 2, *SIZE))


def test_positions_may_come_positionally():
    torch.manual_seed(0)
    model = avggt.patch_model(make_sensitive(build("vggt")), t_early=1).requires_grad_(False)
    images = random_images(1, 2, *SIZE)
    want = model(images)["depth"]
    for block in model.aggregator.global_blocks[:2]:
        target = block if block is model.aggregator.global_blocks[0] else block.attn
        target.register_forward_pre_hook(lambda m, args, kwargs: ((*args, kwargs.pop("pos")), kwargs), with_kwargs=True)
    assert torch.equal(model(images)["depth"], want)


def test_attention_dropout_in_training_is_refused():
    model = avggt.patch_model(build("vggt"), t_early=1)
    model.aggregator.global_blocks[3].attn.attn_drop.p = 0.1
    model.train()
    with pytest.raises(ValueError, match="global layer 3 .* training mode with attention dropout"):
        model(random_images(1, 2, *SIZE))


# ---- look-alikes of each family's trunk: every layer global, or none ----------------------

def _refused(model, *fragments):
    """``patch_model(model, sigma=4)`` refuses with every fragment in its message and leaves the model as it was."""
    with pytest.raises(TypeError) as refusal:
        avggt.patch_model(model, sigma=4)
    for fragment in fragments:
        assert fragment in str(refusal.value), (fragment, str(refusal.value))
    assert not avggt.is_patched(model)
    return str(refusal.value)


def test_mapanything_with_the_all_global_trunk_is_refused_by_name():
    from avggt.testing.mapanything import MultiViewGlobalAttentionTransformerIFR

    model = build("mapanything")
    alternating = model.info_sharing
    model.info_sharing = MultiViewGlobalAttentionTransformerIFR(32, 32, 16, 2, (7, 11))
    model.info_sharing.load_state_dict(alternating.state_dict())  # the same module tree: only the forward differs
    _refused(model, "MapAnything looks like a mapanything model but avggt refuses it",
             "its trunk MultiViewGlobalAttentionTransformerIFR", "runs every layer as global attention",
             "avggt supports UniCeption's MultiViewAlternatingAttentionTransformerIFR trunk (even layers global, odd per view)")
    from avggt.testing.mapanything import _MultiViewTransformer

    model.info_sharing.__class__ = type("MultiViewCrossAttentionTransformerIFR", (_MultiViewTransformer,), {"_global": staticmethod(lambda i: i < 2)})
    _refused(model, "its trunk MultiViewCrossAttentionTransformerIFR", "is not the alternating-attention trunk whose layer layout avggt knows")


def _uniception_input(dim, views=3, grid=(3, 5), seed=0):
    from uniception.models.info_sharing.base import MultiViewTransformerInput

    gen = torch.Generator().manual_seed(seed)
    return MultiViewTransformerInput(features=[torch.randn(1, dim, *grid, generator=gen) for _ in range(views)],
                                     additional_input_tokens=torch.randn(1, dim, 1, generator=gen))


def test_uniception_all_global_trunk_is_refused_and_its_alternating_one_patched():
    """UniCeption's own classes (pip install --no-deps uniception, plus jaxtyping): the issue's
    global look-alike (depth 6, width 128) is refused; the alternating trunk MapAnything
    builds is patched, and at sigma 1 without G2F equals its original."""
    alternating = pytest.importorskip("uniception.models.info_sharing.alternating_attention_transformer",
                                      reason="UniCeption is not installed (.ci/run installs it)")
    MultiViewAlternatingAttentionTransformerIFR = alternating.MultiViewAlternatingAttentionTransformerIFR
    from uniception.models.info_sharing.global_attention_transformer import MultiViewGlobalAttentionTransformerIFR

    torch.manual_seed(0)
    settings = dict(input_embed_dim=128, depth=6, dim=128, num_heads=4, indices=[1, 3], init_values=0.5)
    look_alike = MultiViewGlobalAttentionTransformerIFR(name="global", **settings).eval()
    _refused(look_alike, "MultiViewGlobalAttentionTransformerIFR looks like a mapanything model but avggt refuses it",
             "(uniception.models.info_sharing.global_attention_transformer) runs every layer as global attention",
             "avggt supports UniCeption's MultiViewAlternatingAttentionTransformerIFR trunk")

    trunk = MultiViewAlternatingAttentionTransformerIFR(name="alternating", **settings).eval()
    trunk.use_rand_idx_pe_for_non_reference_views = False  # upstream draws the other views' embeddings at random
    inputs = _uniception_input(128)
    with torch.no_grad():
        want = trunk(inputs)[0]
        avggt.patch_model(trunk, sigma=1, t_early=0)
        assert len(avggt.adapters.detect(trunk).global_blocks()) == 3
        same = trunk(inputs)[0]
        avggt.patch_model(trunk, sigma=4)
        changed = trunk(inputs)[0]
    for a, b, c in zip(same.features, want.features, changed.features):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
        assert (c - b).norm() > 1e-3 * b.norm()


@pytest.mark.parametrize("order", [["frame"], ["global"], ["frame", "global", "frame"]])
def test_vggt_whose_aggregator_does_not_alternate_is_refused(order):
    model = build("vggt")
    model.aggregator.aa_order = order
    _refused(model, f"VGGT looks like a vggt model but avggt refuses it: its aggregator runs aa_order={order}",
             "avggt supports an Aggregator whose frame_blocks and global_blocks alternate (aa_order ['frame', 'global'] or ['global', 'frame'])")


def test_vggt_omega_without_global_layers_or_with_unknown_ones_is_refused():
    model = build("vggt_omega")
    types = model.aggregator.inter_frame_attention_types
    model.aggregator.inter_frame_attention_types = ["register"] * len(types)
    _refused(model, "VGGTOmega looks like a vggt_omega model but avggt refuses it: its trunk has no global attention layers",
             "it supports an Aggregator whose inter_frame_attention_types are 'global' (at least one) or 'register'")
    model.aggregator.inter_frame_attention_types = ["frame"] + types[1:]
    _refused(model, "its aggregator has inter-frame blocks of type 'frame', which avggt does not know")


def test_da3_mono_and_metric_backbones_without_global_layers_are_refused():
    mono = build("da3", alt_start=-1)
    _refused(mono, "DepthAnything3Net looks like a da3 model but avggt refuses it: its trunk has no global attention layers",
             "it supports a DINOv2 backbone with alternating attention from alt_start on")
