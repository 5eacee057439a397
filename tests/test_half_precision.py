"""Half precision on the users' conditions (issue 38): fp16 and bf16, inputs cast or under CPU
autocast, tens of thousands of tokens whose keys and values have a large mean (a checkpoint's
q / k norms have learned biases), on every path of the kernels (whole sequence, a KeyStream a
chunk of tokens at a time, causal frame by frame, the frame-parallel join), against an
independent float64 formula on the same (rounded) inputs.

Each reduction over many tokens (the dropped sums, the mean, the merges) must accumulate in
float32: an fp16 sum of 10,000 keys of mean 8 passes fp16's largest value, 65,504."""

from __future__ import annotations

import functools
import math

import pytest
import torch

import avggt
from avggt import select_tokens, subsampled_attention
from avggt.kernels import join_key_sets as join_shards
from avggt.kernels import KeyStream, causal_subsampled_attention
from avggt.kernels.terms import local_keys
from avggt.selection import Layout
from avggt.testing import build, make_sensitive, random_images
from oracle import rel, tensors_of, trunk_outputs

MEAN, STD = 8.0, 0.3
TOL = {torch.float16: 4e-3, torch.bfloat16: 2e-2}  # of the largest output: the issue's bounds
HALF = list(TOL)
BACKENDS = ["reference", "sdpa"]
STRIDES = (12, 14)  # 9 x 9 kept patches of a 100 x 120 grid, 3 x 2 of a 37 x 28 one


def tokens(layout: Layout, heads: int = 1, head_dim: int = 16, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """float64 q, k, v ``[batch, heads, T, head_dim]`` of mean 8 and std 0.3 in every channel."""
    gen = torch.Generator().manual_seed(seed)
    shape = (layout.batch, heads, layout.num_tokens, head_dim)
    return tuple(MEAN + STD * torch.randn(shape, generator=gen, dtype=torch.float64) for _ in range(3))


def oracle(q, k, v, dropped, frame_tokens=None, count=False, rows_at_once=1 << 22):
    """Subsampled attention by hand in float64 (DESIGN.md section 2), queries a chunk at a time
    (no T x T matrix): each query over the kept keys, its own key where dropped, the mean of
    the dropped ones. ``frame_tokens``: causal (DESIGN.md section 8), the queries of a frame
    see the tokens of the frames up to theirs."""
    T, D = q.shape[-2], q.shape[-1]
    scale = D**-0.5
    out = torch.empty_like(q)
    ends = list(range(frame_tokens, T + 1, frame_tokens)) if frame_tokens else [T]
    start = 0
    for end in ends:
        seen_dropped = dropped[:end]
        kept = (~seen_dropped).nonzero()[:, 0]
        k_kept, v_kept = k[:, :, kept], v[:, :, kept]
        n = int(seen_dropped.sum())
        k_mean = k[:, :, :end][:, :, seen_dropped].mean(2)
        v_mean = v[:, :, :end][:, :, seen_dropped].mean(2)
        step = max(1, rows_at_once // max(1, kept.numel()))
        for first in range(start, end, step):
            rows = slice(first, min(end, first + step))
            q_r = q[:, :, rows]
            own = ((q_r * k[:, :, rows]).sum(-1) * scale).masked_fill(~dropped[rows], float("-inf"))
            mean = (q_r * k_mean[:, :, None]).sum(-1) * scale + (math.log(n) if count else 0.0)
            probs = torch.softmax(torch.cat([q_r @ k_kept.transpose(-1, -2) * scale, own[..., None], mean[..., None]], -1), -1)
            K = kept.numel()
            out[:, :, rows] = probs[..., :K] @ v_kept + probs[..., K, None] * v[:, :, rows] + probs[..., K + 1, None] * v_mean[:, :, None]
        start = end
    return out


def error(out: torch.Tensor, want: torch.Tensor) -> float:
    """Largest deviation relative to the largest output (inf where ``out`` is not finite)."""
    if not torch.isfinite(out).all():
        return math.inf
    return ((out.double() - want).abs().max() / want.abs().max()).item()


def rounded(dtype, *tensors):
    """The inputs as the half-precision run sees them, back in float64 (the oracle's inputs)."""
    return tuple(t.to(dtype).double() for t in tensors)


def run(how: str, dtype: torch.dtype, fn, *tensors):
    """``fn`` on the inputs cast to ``dtype`` (``how="cast"``) or in float32 under CPU autocast."""
    if how == "cast":
        return fn(*(t.to(dtype) for t in tensors))
    with torch.autocast("cpu", dtype=dtype):
        return fn(*(t.float() for t in tensors))


# ---- the whole sequence at 100k tokens -------------------------------------------------------

LONG = Layout(batch=1, frames=100, grid=(37, 28), specials=1)  # 103,700 tokens: 100 frames of 518 x 392
LONG_STRIDES = (37, 28)  # a frame keeps its special and one patch: the oracle's cost is queries x kept keys


@functools.lru_cache(maxsize=None)
def long_case(dtype):
    q, k, v = tokens(LONG)
    sel = select_tokens(LONG, LONG_STRIDES, ())
    return q, k, v, sel, oracle(*rounded(dtype, q, k, v), sel.dropped, count=True)


@pytest.mark.parametrize("how", ["cast", "autocast"])
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", HALF)
def test_100k_tokens_of_mean_8_stay_within_the_dtypes_error(dtype, backend, how):
    """The issue's bound: fp16 within 4e-3 of float64, bf16 within 2e-2, finite (before the fix
    the fp16 dropped sums overflowed: inf / NaN)."""
    q, k, v, sel, want = long_case(dtype)
    out = run(how, dtype, lambda q, k, v: subsampled_attention(q, k, v, sel.kept, sel.dropped, mean_weight="count", backend=backend), q, k, v)
    assert out.dtype == dtype
    assert error(out, want) < TOL[dtype]


# ---- the other paths at tens of thousands of tokens ---------------------------------------------

MID = Layout(batch=1, frames=30, grid=(37, 28), specials=5)  # 31,230 tokens


@functools.lru_cache(maxsize=None)
def mid_case(dtype):
    q, k, v = tokens(MID, heads=2, seed=1)
    sel = select_tokens(MID, STRIDES, (0,))
    return q, k, v, sel, oracle(*rounded(dtype, q, k, v), sel.dropped, count=True)


@pytest.mark.parametrize("how", ["cast", "autocast"])
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", HALF)
def test_keys_streamed_in_chunks_of_10k_tokens(dtype, backend, how):
    """A KeyStream as the memory modes build it (in the dtype attention computes in), chunks of
    10,000 tokens: each chunk's dropped sum alone passes fp16's range."""
    q, k, v, sel, want = mid_case(dtype)
    chunk = 10_000

    def attend(q, k, v):
        stream = KeyStream(sel.kept.numel(), sel.dropped, sums=True, own=True)
        half = (q.to(dtype), k.to(dtype), v.to(dtype))  # under autocast the caller computes q / k / v in it
        for start, kept in zip(range(0, q.shape[2], chunk), sel.kept_in_chunks(chunk), strict=True):
            rows = slice(start, start + chunk)
            stream.add(rows, kept, *(t[:, :, rows] for t in half))
        return subsampled_attention(q, stream, v, sel.kept, sel.dropped, mean_weight="count", backend=backend)

    assert error(run(how, dtype, attend, q, k, v), want) < TOL[dtype]


BIG_FRAMES = Layout(batch=1, frames=3, grid=(100, 120), specials=5)  # 3 frames of 12,005 tokens (1400 x 1680 pixels)


@pytest.mark.parametrize("how", ["cast", "autocast"])
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", HALF)
def test_causal_frame_by_frame(dtype, backend, how):
    """A causal model's frames one at a time, each its own KeySet joined to the cache's running
    sums (frames of 12,005 tokens: one frame's dropped sum passes fp16's range)."""
    q, k, v = tokens(BIG_FRAMES, seed=2)
    P = BIG_FRAMES.tokens_per_frame
    frames = [select_tokens(Layout(batch=1, frames=1, grid=BIG_FRAMES.grid, specials=5, frame_offset=f), STRIDES, ())
              for f in range(BIG_FRAMES.frames)]
    dropped = torch.cat([s.dropped for s in frames])
    want = oracle(*rounded(dtype, q, k, v), dropped, frame_tokens=P, count=True)

    def attend(q, k, v):
        past, outs = None, []
        for f, sel in enumerate(frames):
            rows = slice(f * P, (f + 1) * P)
            out, past = causal_subsampled_attention(q[:, :, rows], k[:, :, rows], v[:, :, rows], sel.kept, sel.dropped, past,
                                                    mean_weight="count", backend=backend)
            outs.append(out)
        assert past.k_sum.dtype == torch.float32 and past.num_dropped == int(dropped.sum())
        return torch.cat(outs, dim=2)

    assert error(run(how, dtype, attend, q, k, v), want) < TOL[dtype]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", HALF)
def test_frame_parallel_join_of_two_shards(dtype, backend):
    """Two shards of 15 frames (15,615 tokens each), each shard's key set from its own tokens,
    joined as the frame-parallel mode joins them, each shard's queries against the join."""
    q, k, v, sel, want = mid_case(dtype)
    P, half = MID.tokens_per_frame, MID.frames // 2
    shards = []
    for offset in (0, half):
        layout = Layout(batch=1, frames=half, grid=MID.grid, specials=5, frame_offset=offset)
        rows = slice(offset * P, (offset + half) * P)
        shards.append((select_tokens(layout, STRIDES, (0,)), *(t[:, :, rows].to(dtype) for t in (q, k, v))))
    joined = join_shards([local_keys(k_, v_, s.kept, s.dropped, sums=True) for s, _, k_, v_ in shards])
    assert joined.k_sum.dtype == torch.float32
    out = torch.cat([subsampled_attention(q_, k_, v_, s.kept, s.dropped, mean_weight="count", backend=backend, combine=lambda _: joined)
                     for s, q_, k_, v_ in shards], dim=2)
    assert error(out, want) < TOL[dtype]


# ---- whole patched models under autocast ---------------------------------------------------------

FAMILIES = ["vggt", "pi3", "vggt_omega", "da3", "mapanything", "streamvggt"]
SMALL = {"pi3": dict(dec_depth=4)}  # fewer blocks where the stand-in allows it
K_BIAS, Q_BIAS = 32.0, 1.0  # the q / k norms' biases (a random model's are zero; a checkpoint's are not)


def biased_model(family: str) -> torch.nn.Module:
    """A family's stand-in with its q / k norms biased: keys of mean ``K_BIAS`` per channel."""
    torch.manual_seed(0)
    model = make_sensitive(build(family, **SMALL.get(family, {}))).requires_grad_(False)
    with torch.no_grad():
        for name, module in model.named_modules():
            if name.endswith(("k_norm", "q_norm")) and getattr(module, "bias", None) is not None:
                module.bias.fill_(K_BIAS if name.endswith("k_norm") else Q_BIAS)
    return model


def model_inputs(family: str, frames: int, dtype=torch.float64):
    """``frames`` images of 3 x 5 patches, as ``family``'s forward takes them."""
    H, W = (48, 80) if family == "vggt_omega" else (42, 70)
    images = random_images(1, frames, H, W, 0, dtype)
    return [{"img": images[:, f]} for f in range(frames)] if family in ("mapanything", "streamvggt") else images


def trunk(model, family, dtype):
    """The trunk's outputs (oracle.trunk_outputs), float64 or under CPU autocast in ``dtype``."""
    if dtype == torch.float64:
        return trunk_outputs(model.double(), model_inputs(family, FRAMES))[0]
    with torch.autocast("cpu", dtype=dtype):
        return trunk_outputs(model.float(), model_inputs(family, FRAMES, torch.float32))[0]


FRAMES = 4


@pytest.mark.parametrize("dtype", HALF)
@pytest.mark.parametrize("family", FAMILIES)
def test_whole_patched_model_under_autocast_within_the_dtypes_own_error(family, dtype):
    """Each family's patched stand-in, biased q / k norms, under fp16 / bf16 autocast against its
    float64 run: finite, and within 3x the error the same autocast gives the unpatched model
    (the dtype's own error on this model; DESIGN.md section 6: ~5e-3 for bf16)."""
    model = biased_model(family)
    own = rel(trunk(model, family, dtype), trunk(model, family, torch.float64))
    assert math.isfinite(own) and own < 0.1
    avggt.patch_model(model, sigma=4, t_early=1)
    want = trunk(model, family, torch.float64)
    got = trunk(model, family, dtype)
    assert torch.isfinite(got).all()
    assert rel(got, want) < 3 * own


@pytest.mark.slow
def test_the_issues_vggt_aggregator_in_fp16_is_finite_and_close_to_unpatched():
    """Issue 38's repro: a VGGT aggregator 64 wide with 2 + 2 blocks, k_norm bias 4, 80 frames of
    224 x 224 (20,880 tokens) under fp16 autocast, patched with sigma 4 and t_early 0: its output
    was not finite (the dropped sums overflowed). Now it is within fp16's error of the same
    patched model in float32, which stays as close to the unpatched model as before."""
    torch.manual_seed(0)
    model = make_sensitive(build("vggt_aggregator", embed_dim=64, depth=2)).requires_grad_(False)
    with torch.no_grad():
        for name, module in model.named_modules():
            if name.endswith("k_norm"):
                module.bias.fill_(4.0)
    images = random_images(1, 80, 224, 224)

    def tokens(half: bool) -> torch.Tensor:
        with torch.autocast("cpu", dtype=torch.float16, enabled=half):
            return tensors_of(model(images)[0]).float()

    unpatched = tokens(False)
    avggt.patch_model(model, sigma=4, t_early=0)
    patched16, patched32 = tokens(True), tokens(False)
    assert torch.isfinite(patched16).all()
    assert rel(patched16, patched32) < 5e-3
    assert rel(patched16, unpatched) < rel(patched32, unpatched) + 5e-3
