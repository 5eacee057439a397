"""Independent oracles for the tests: a dense masked formula for one SGA layer, a loop that
builds the kept set token by token, and a model-level reference that recomputes chosen
global blocks by hand (through forward hooks), never touching avggt's code paths."""

from __future__ import annotations

import dataclasses
import math
import threading
from contextlib import contextmanager

import torch
import torch.nn.functional as F


def kept_mask_loop(frames, grid, specials, strides, whole_frames=(), frame_offset=0, specials_last=False, extra=0):
    """Bool ``[frames * P + extra]``: which tokens of one scene are kept, decided one token at
    a time (specials before or after each frame's patches; the scene's extra tokens last)."""
    n_h, n_w = grid
    s_h, s_w = strides
    keep = []
    for f in range(frames):
        patches = [f + frame_offset in whole_frames or (r % s_h == 0 and c % s_w == 0) for r in range(n_h) for c in range(n_w)]
        keep += patches + [True] * specials if specials_last else [True] * specials + patches
    return torch.tensor(keep + [True] * extra)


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


def dense_causal_sga(q, k, v, keep, tokens_per_frame, *, diagonal=True, mean=True, count=False, sees=None):
    """One causal SGA layer (DESIGN.md section 8) from a dense ``T x T`` logit matrix: query
    ``i`` of frame ``f(i)`` sees the kept keys of frames up to ``f(i)``, its own key when it is
    dropped, and one column for the mean key / value of the dropped tokens of frames up to
    ``f(i)`` (none while there are none), ``+ log`` of their number under ``count``. With
    ``sees`` (bool ``[frames, frames]``, query frame by key frame: a windowed model, section
    9) the frames each query sees are those instead of ``0..f(i)``."""
    T, D = q.shape[-2], q.shape[-1]
    scale = D**-0.5
    frame = torch.arange(T) // tokens_per_frame
    seen = frame[None, :] <= frame[:, None] if sees is None else sees[frame][:, frame]  # [query, key]
    dropped = ~keep
    allowed = keep[None, :] & seen
    if diagonal:
        allowed |= torch.diag(dropped)
    logits = (q @ k.transpose(-1, -2) * scale).masked_fill(~allowed, float("-inf"))
    if not mean:
        return torch.softmax(logits, dim=-1) @ v
    weights = (dropped[None, :] & seen).to(q.dtype)  # [query, key]: the dropped keys each query's mean is over
    n = weights.sum(-1)  # [query]
    k_mean = (weights @ k) / n.clamp(min=1)[:, None]  # [B, H, T, D]
    v_mean = (weights @ v) / n.clamp(min=1)[:, None]
    column = (q * k_mean).sum(-1, keepdim=True) * scale
    if count:
        column = column + n.clamp(min=1).log()[:, None]
    column = column.masked_fill((n == 0)[:, None], float("-inf"))
    probs = torch.softmax(torch.cat([logits, column], dim=-1), dim=-1)
    return probs[..., :T] @ v + probs[..., T:] * v_mean


def normalized_rope_by_hand(tokens, positions, base=100.0):
    """DINOv3-style normalised 2D RoPE written out per token: the grid is ``positions.max() + 1``
    rows and columns, cell ``(r, c)`` at coordinates ``y = 2 (r + 1/2) / H - 1``,
    ``x = 2 (c + 1/2) / W - 1``; frequency ``i`` of ``D / 4`` turns dimension ``i`` (by ``y``)
    and ``D / 4 + i`` (by ``x``) with their partners ``D / 2`` further on, by
    ``2 pi coordinate / base ** (4 i / D)``."""
    B, heads, N, D = tokens.shape
    H, W = int(positions[..., 0].max()) + 1, int(positions[..., 1].max()) + 1
    y = 2 * (positions[..., 0].double() + 0.5) / H - 1  # [B, N]
    x = 2 * (positions[..., 1].double() + 0.5) / W - 1
    quarter = D // 4
    period = base ** (4 * torch.arange(quarter, dtype=torch.float64) / D)
    angle = torch.cat([y[..., None], x[..., None]], dim=-1).repeat_interleave(quarter, -1)  # [B, N, D / 2]
    angle = 2 * math.pi * angle / period.repeat(2)
    cos, sin = angle.cos()[:, None].to(tokens.dtype), angle.sin()[:, None].to(tokens.dtype)
    first, second = tokens[..., : D // 2], tokens[..., D // 2 :]
    return torch.cat([first * cos - second * sin, second * cos + first * sin], dim=-1)


def _qkv_by_hand(attn, h, pos):
    B, N, C = h.shape
    qkv = attn.qkv(h).view(B, N, 3, attn.num_heads, C // attn.num_heads)
    q, k, v = (qkv[:, :, i].transpose(1, 2) for i in range(3))
    if getattr(attn, "q_norm", None) is not None:
        q, k = attn.q_norm(q), attn.k_norm(k)
    if getattr(attn, "rope", None) is not None and pos is not None:
        q, k = attn.rope(q, pos), attn.rope(k, pos)
    return q, k.to(q.dtype), v.to(q.dtype)


def block_by_hand(block, x, pos, attend):
    """A pre-norm block with its softmax replaced by ``attend(q, k, v)``."""
    B, N, C = x.shape
    q, k, v = _qkv_by_hand(block.attn, block.norm1(x), pos)
    out = attend(q, k, v).transpose(1, 2).reshape(B, N, C)
    x = x + block.ls1(block.attn.proj(out))
    return x + block.ls2(block.mlp(block.norm2(x)))


def global_blocks_of(model):
    """The global blocks of each stand-in family, read off its structure here."""
    if hasattr(model, "decoder"):
        return list(model.decoder)[1::2]
    for m in model.modules():
        if hasattr(m, "inter_frame_blocks"):  # VGGT-Omega: the "global" inter-frame layers
            return [b for b, kind in zip(m.inter_frame_blocks, m.inter_frame_attention_types) if kind == "global"]
        if hasattr(m, "alt_start"):  # Depth Anything 3: odd blocks from alt_start on
            return [b for i, b in enumerate(m.blocks) if i >= m.alt_start and i % 2 == 1]
        if hasattr(m, "self_attention_blocks"):  # MapAnything: even layers
            return list(m.self_attention_blocks)[0::2]
    return list(next(m for m in model.modules() if hasattr(m, "global_blocks")).global_blocks)  # VGGT's aggregator, WorldMirror's trunk


@contextmanager
def reference_model(model, modes, frames, grid, specials, keep=None, diagonal=True, mean=True, count=False, causal=False, sees=None):
    """While active, global block ``g`` of the (unpatched) ``model`` runs as ``modes[g]``:
    ``"global"`` (untouched), ``"frame"`` (per-frame layout; tokens after the frames pass
    by), ``"mean"`` (G2M: every query gets the mean value) or ``"sga"`` (the dense masked
    formula with the kept mask ``keep``; its causal form with ``causal``, over the frames
    ``sees`` says where given)."""
    P = specials + grid[0] * grid[1]

    def hook_for(mode):
        def hook(block, args, kwargs, output):
            x = args[0]
            pos = kwargs.get("pos", kwargs.get("xpos", args[1] if len(args) > 1 else None))
            pos = pos if torch.is_tensor(pos) else None
            B = x.shape[0]
            if mode == "mean":
                return block_by_hand(block, x, pos, lambda q, k, v: v.mean(2, keepdim=True).expand_as(v))
            if mode == "frame":
                n = frames * P
                frame_pos = None if pos is None else pos[:, :n].reshape(B * frames, P, 2)
                out = block_by_hand(block, x[:, :n].reshape(B * frames, P, -1), frame_pos, F.scaled_dot_product_attention)
                return torch.cat([out.reshape(B, n, -1), x[:, n:]], dim=1)
            if causal:
                return block_by_hand(block, x, pos, lambda q, k, v: dense_causal_sga(q, k, v, keep, P, diagonal=diagonal, mean=mean,
                                                                                     count=count, sees=sees))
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


def tensors_of(found):
    """Every tensor in nested dicts, lists, tuples and dataclasses, flattened into one; a
    dict's "images" (the input, passed through) left out."""
    if dataclasses.is_dataclass(found):
        found = [getattr(found, f.name) for f in dataclasses.fields(found)]
    if isinstance(found, dict):
        found = [v for k, v in sorted(found.items()) if k != "images"]
    if isinstance(found, (list, tuple)):
        parts = [tensors_of(f) for f in found if f is not None and not isinstance(f, (int, float, str))]
        return torch.cat([p for p in parts if p.numel()]) if parts else torch.zeros(0)
    return found.reshape(-1)


def trunk_module(model):
    """The module whose output is what the trunk hands the heads, per stand-in family."""
    for name in ("info_sharing", "backbone", "aggregator", "visual_geometry_transformer"):
        if hasattr(model, name):
            return getattr(model, name)
    return model


def trunk_outputs(model, inputs):
    """Every tensor the trunk hands the heads, stacked (pi3: its last two decoder blocks;
    the others: their trunk module's output); plus the model's head outputs."""
    captured = []
    hooked = list(model.decoder)[-2:] if hasattr(model, "decoder") else [trunk_module(model)]
    handles = [m.register_forward_hook(lambda m, a, o: captured.append(o)) for m in hooked]
    try:
        heads = model(inputs)
    finally:
        for h in handles:
            h.remove()
    trunk = tensors_of(captured)
    return trunk, (tensors_of(heads) if isinstance(heads, (dict, list)) else trunk)


def assert_same_in_two_threads(run, inputs, want, rounds=3):
    """``run(inputs[i])`` in thread ``i`` of two, ``rounds`` times, each round started together
    (so calls on different shapes overlap), equals ``want[i]`` every time."""
    barrier = threading.Barrier(2)
    errors, results = [], {}

    def work(i):
        try:
            with torch.no_grad():
                for r in range(rounds):
                    barrier.wait()
                    results[i, r] = run(inputs[i])
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(results) == 2 * rounds
    for (i, _), got in results.items():
        torch.testing.assert_close(got, want[i], atol=1e-6, rtol=1e-6)


def rel(a, b):
    """Relative L2 deviation of ``a`` from ``b``."""
    return ((a.double() - b.double()).norm() / b.double().norm()).item()
