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
        from avggt.testing.vggt import _per_frame
        from avggt.testing.layers import special_positions

        tokens = torch.cat([_per_frame(self.camera_token, B, S), _per_frame(self.register_token, B, S), self.patch_embed(x)], 1)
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
