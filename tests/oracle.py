"""Independent oracles for the tests: a dense masked formula for one SGA layer, a loop that
builds the kept set token by token, and a model-level reference that recomputes chosen
global blocks by hand (through forward hooks), never touching avggt's code paths."""

from __future__ import annotations

import math
from contextlib import contextmanager

import torch
import torch.nn.functional as F


def kept_mask_loop(frames, grid, specials, strides, whole_frames=(), frame_offset=0):
    """Bool ``[frames * P]``: which tokens of one scene are kept, decided one token at a time."""
    n_h, n_w = grid
    s_h, s_w = strides
    keep = []
    for f in range(frames):
        keep += [True] * specials
        for r in range(n_h):
            for c in range(n_w):
                keep.append(f + frame_offset in whole_frames or (r % s_h == 0 and c % s_w == 0))
    return torch.tensor(keep)


def dense_sga(q, k, v, keep, *, diagonal=True, mean=True, count=False):
    """One SGA layer from a dense ``T x T`` masked logit matrix plus a mean column (DESIGN.md 2)."""
    T, D = q.shape[-2], q.shape[-1]
    scale = D**-0.5
    dropped = ~keep
    logits = q @ k.transpose(-1, -2) * scale
    allowed = keep.expand(T, T).clone()
    if diagonal:
        allowed |= torch.diag(dropped)
    logits = logits.masked_fill(~allowed, float("-inf"))
    values = v
    n = int(dropped.sum())
    if mean and n > 0:
        k_mean = k[:, :, dropped].mean(2, keepdim=True)
        v_mean = v[:, :, dropped].mean(2, keepdim=True)
        column = q @ k_mean.transpose(-1, -2) * scale + (math.log(n) if count else 0.0)
        logits = torch.cat([logits, column], dim=-1)
        values = torch.cat([v, v_mean], dim=2)
    return torch.softmax(logits, dim=-1) @ values


def _qkv_by_hand(attn, h, pos):
    B, N, C = h.shape
    qkv = attn.qkv(h).view(B, N, 3, attn.num_heads, C // attn.num_heads)
    q, k, v = (qkv[:, :, i].transpose(1, 2) for i in range(3))
    q, k = attn.q_norm(q), attn.k_norm(k)
    return attn.rope(q, pos), attn.rope(k, pos), v


def block_by_hand(block, x, pos, attend):
    """A pre-norm block with its softmax replaced by ``attend(q, k, v)``."""
    B, N, C = x.shape
    q, k, v = _qkv_by_hand(block.attn, block.norm1(x), pos)
    out = attend(q, k, v).transpose(1, 2).reshape(B, N, C)
    x = x + block.ls1(block.attn.proj(out))
    return x + block.ls2(block.mlp(block.norm2(x)))


def global_blocks_of(model):
    if hasattr(model, "decoder"):
        return list(model.decoder)[1::2]
    return list(getattr(model, "aggregator", model).global_blocks)


@contextmanager
def reference_model(model, modes, frames, grid, specials, keep=None, diagonal=True, mean=True, count=False):
    """While active, global block ``g`` of the (unpatched) ``model`` runs as ``modes[g]``:
    ``"global"`` (untouched), ``"frame"`` (per-frame layout), ``"mean"`` (G2M: every query
    gets the mean value) or ``"sga"`` (the dense masked formula with the kept mask ``keep``)."""
    P = specials + grid[0] * grid[1]

    def hook_for(mode):
        def hook(block, args, kwargs, output):
            x = args[0]
            pos = kwargs.get("pos", kwargs.get("xpos"))
            B = x.shape[0]
            if mode == "mean":
                return block_by_hand(block, x, pos, lambda q, k, v: v.mean(2, keepdim=True).expand_as(v))
            if mode == "frame":
                out = block_by_hand(
                    block, x.reshape(B * frames, P, -1), pos.reshape(B * frames, P, 2), F.scaled_dot_product_attention
                )
                return out.reshape(x.shape)
            return block_by_hand(
                block, x, pos, lambda q, k, v: dense_sga(q, k, v, keep, diagonal=diagonal, mean=mean, count=count)
            )

        return hook

    handles = [
        blk.register_forward_hook(hook_for(mode), with_kwargs=True)
        for blk, mode in zip(global_blocks_of(model), modes)
        if mode != "global"
    ]
    try:
        yield model
    finally:
        for h in handles:
            h.remove()


def schedule(num_global, t_early, t_end=None, sga=True):
    """The mode of every global layer under AVGGT's schedule."""
    return [
        "frame" if g < t_early or (t_end is not None and g > t_end) else ("sga" if sga else "global")
        for g in range(num_global)
    ]


def trunk_outputs(model, images):
    """Every tensor the trunk hands the heads, stacked: VGGT's aggregator list, pi3's last
    two decoder blocks; plus the model's head outputs."""
    captured = []
    if hasattr(model, "decoder"):
        handles = [b.register_forward_hook(lambda m, a, o: captured.append(o)) for b in list(model.decoder)[-2:]]
        try:
            heads = model(images)
        finally:
            for h in handles:
                h.remove()
        trunk = torch.cat([c.reshape(-1) for c in captured])
    else:
        agg = getattr(model, "aggregator", model)
        handle = agg.register_forward_hook(lambda m, a, o: captured.append(o[0]))
        try:
            heads = model(images)
        finally:
            handle.remove()
        trunk = torch.cat([t.reshape(-1) for t in captured[0]])
    if isinstance(heads, dict):
        heads = torch.cat([v.reshape(-1) for k, v in sorted(heads.items()) if torch.is_tensor(v) and k != "images"])
    else:
        heads = trunk
    return trunk, heads


def rel(a, b):
    """Relative L2 deviation of ``a`` from ``b``."""
    return ((a.double() - b.double()).norm() / b.double().norm()).item()
