"""The fused and reference kernels against a float64 dense masked brute force."""

import itertools

import pytest
import torch

from avggt import BackendUnavailable, select_tokens, sigma_to_strides, subsampled_attention
from avggt.kernels import MEAN_WEIGHTS, KeyStream, attention_dtype, subsampled_attention_chunks
from avggt.kernels.reference import reference_attention
from avggt.kernels.terms import local_keys, own_key_dots
from avggt.selection import Layout, Selection
from oracle import dense_sga, kept_mask_loop

SIGMAS = [1, 2, 4, 6, 9, (3, 2)]


def make_case(batch, frames, grid, sigma, whole=(0,), heads=2, head_dim=8, seed=0, specials=5):
    layout = Layout(batch=batch, frames=frames, grid=grid, specials=specials)
    strides = sigma_to_strides(sigma)
    sel = select_tokens(layout, strides, whole)
    gen = torch.Generator().manual_seed(seed)
    q, k, v = (torch.randn(batch, heads, layout.num_tokens, head_dim, generator=gen, dtype=torch.float64) for _ in range(3))
    keep = kept_mask_loop(frames, grid, specials, strides, whole)
    return q, k, v, sel, keep


def check_all_backends(q, k, v, sel, keep, tol32=2e-6, **flags):
    count = flags.get("mean_weight") == "count"
    expected = dense_sga(q, k, v, keep, diagonal=flags["diagonal"], mean=flags["mean"], count=count)
    for backend in ("reference", "sdpa"):
        out64 = subsampled_attention(q, k, v, sel.kept, sel.dropped, backend=backend, **flags)
        assert torch.isfinite(out64).all()
        torch.testing.assert_close(out64, expected, atol=1e-12, rtol=1e-10)
        out32 = subsampled_attention(q.float(), k.float(), v.float(), sel.kept, sel.dropped, backend=backend, **flags)
        assert out32.dtype == torch.float32 and torch.isfinite(out32).all()
        torch.testing.assert_close(out32.double(), expected, atol=tol32, rtol=0)


@pytest.mark.parametrize("sigma", SIGMAS)
@pytest.mark.parametrize(
    "diagonal,mean,mean_weight",
    [(d, m, w) for d, m, w in itertools.product([True, False], [True, False], ["single", "count"])],
)
def test_every_flag_combination_matches_dense_formula(sigma, diagonal, mean, mean_weight):
    q, k, v, sel, keep = make_case(batch=2, frames=2, grid=(5, 7), sigma=sigma)
    check_all_backends(q, k, v, sel, keep, diagonal=diagonal, mean=mean, mean_weight=mean_weight)


@pytest.mark.parametrize("grid", [(4, 4), (5, 7), (7, 5), (6, 9)])
@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize("frames", [1, 2, 7])
@pytest.mark.parametrize("sigma,whole", [((3, 2), (0,)), (4, ()), (9, (0,))])
def test_shapes_batches_and_frame_counts(grid, batch, frames, sigma, whole):
    q, k, v, sel, keep = make_case(batch, frames, grid, sigma, whole, seed=frames)
    check_all_backends(q, k, v, sel, keep, diagonal=True, mean=True, mean_weight="count")


@pytest.mark.parametrize("backend", ["reference", "sdpa"])
@pytest.mark.parametrize("flags", [dict(diagonal=True, mean=True, mean_weight="single"), dict(diagonal=True, mean=True, mean_weight="count"),
                                   dict(diagonal=False, mean=False, mean_weight="single")])
@pytest.mark.parametrize("chunk", [1, 13, 10_000])
def test_query_chunks_are_the_rows_of_the_whole_output(backend, flags, chunk):
    """The pieces, in order, cover every query once and equal the dense formula (a 5 x 7
    grid over 3 frames and 2 scenes: 13 queries a piece divides nothing)."""
    q, k, v, sel, keep = make_case(2, 3, (5, 7), 4)
    expected = dense_sga(q, k, v, keep, diagonal=flags["diagonal"], mean=flags["mean"], count=flags["mean_weight"] == "count")
    pieces = list(subsampled_attention_chunks(q, k, v, sel.kept, sel.dropped, chunk=chunk, backend=backend, **flags))
    starts = [rows.start for rows, _ in pieces]
    assert starts == list(range(0, q.shape[2], chunk))
    torch.testing.assert_close(torch.cat([out for _, out in pieces], dim=2), expected, atol=1e-12, rtol=1e-10)


def stream_of(q, k, v, sel, token_chunk, sums=True, own=True):
    """A KeyStream as the memory modes build it: every token's q / k / v a chunk of
    ``token_chunk`` tokens at a time, with the kept indices of each chunk."""
    stream = KeyStream(sel.kept.numel(), sel.dropped, sums=sums, own=own)
    for start, kept in zip(range(0, q.shape[2], token_chunk), sel.kept_in_chunks(token_chunk), strict=True):
        rows = slice(start, start + token_chunk)
        stream.add(rows, kept, q[:, :, rows], k[:, :, rows], v[:, :, rows])
    return stream


@pytest.mark.parametrize("backend", ["reference", "sdpa"])
@pytest.mark.parametrize("flags", [dict(diagonal=True, mean=True, mean_weight="single"), dict(diagonal=True, mean=True, mean_weight="count"),
                                   dict(diagonal=True, mean=False, mean_weight="single"), dict(diagonal=False, mean=True, mean_weight="count")])
@pytest.mark.parametrize("grid,sigma,whole,token_chunk", [((5, 7), 4, (0,), 13), ((37, 28), 4, (0,), 500), ((6, 9), (3, 2), (), 1), ((4, 4), 1, (0,), 7)])
def test_keys_streamed_a_chunk_of_tokens_at_a_time_give_the_dense_formula(backend, flags, grid, sigma, whole, token_chunk):
    """k given as a KeyStream (sums and own-key dots taken a chunk of tokens at a time,
    chunks that divide nothing; sigma 1: nothing dropped) gives the dense formula, whole and
    in query pieces."""
    q, k, v, sel, keep = make_case(2, 3, grid, sigma, whole, seed=3)
    expected = dense_sga(q, k, v, keep, diagonal=flags["diagonal"], mean=flags["mean"], count=flags["mean_weight"] == "count")
    stream = stream_of(q, k, v, sel, token_chunk, sums=flags["mean"], own=flags["diagonal"])
    torch.testing.assert_close(subsampled_attention(q, stream, v, sel.kept, sel.dropped, backend=backend, **flags), expected, atol=1e-12, rtol=1e-10)
    pieces = subsampled_attention_chunks(q, stream, v, sel.kept, sel.dropped, chunk=29, backend=backend, **flags)
    torch.testing.assert_close(torch.cat([out for _, out in pieces], dim=2), expected, atol=1e-12, rtol=1e-10)


def test_a_stream_without_what_the_flags_need_is_refused():
    q, k, v, sel, _ = make_case(1, 2, (4, 4), 4)
    with pytest.raises(ValueError, match="KeyStream built without the own-key dots or dropped sums"):
        subsampled_attention(q, stream_of(q, k, v, sel, 5, sums=False), v, sel.kept, sel.dropped)
    with pytest.raises(ValueError, match="KeyStream built without the own-key dots or dropped sums"):
        subsampled_attention(q, stream_of(q, k, v, sel, 5, own=False), v, sel.kept, sel.dropped)
    with pytest.raises(ValueError, match="share one floating dtype"):
        subsampled_attention(q.float(), stream_of(q, k, v, sel, 5), v.float(), sel.kept, sel.dropped)
    with pytest.raises(ValueError, match=r"KeyStream of \d+ kept keys, but kept holds \d+ indices"):
        subsampled_attention(q, stream_of(q, k, v, sel, 5), v, sel.kept[:-1], sel.dropped)
    chunks = sel.kept_in_chunks(5)
    partial = KeyStream(sel.kept.numel(), sel.dropped, sums=True, own=True)
    partial.add(slice(0, 5), chunks[0], q[:, :, :5], k[:, :, :5], v[:, :, :5])
    with pytest.raises(ValueError, match=r"KeyStream that has taken in 5 of its \d+ tokens"):
        subsampled_attention(q, partial, v, sel.kept, sel.dropped)
    with pytest.raises(ValueError, match=r"takes the tokens in order: it has taken 5 of \d+ .* given tokens 10:15"):
        partial.add(slice(10, 15), chunks[2], q[:, :, 10:15], k[:, :, 10:15], v[:, :, 10:15])
    with pytest.raises(ValueError, match="not made by select_tokens"):
        Selection(kept=sel.kept, dropped=sel.dropped).kept_in_chunks(5)


def test_query_chunks_refuse_a_bad_chunk_and_autocast_names_its_dtype():
    q, k, v, sel, _ = make_case(1, 2, (4, 4), 4)
    with pytest.raises(ValueError, match="chunk must be a positive"):
        next(subsampled_attention_chunks(q, k, v, sel.kept, sel.dropped, chunk=0))
    assert attention_dtype("cpu") is None
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert attention_dtype("cpu") == torch.bfloat16


def test_vggt_resolution_grid():
    """518 x 392 images: a 37 x 28 patch grid, not divisible by stride 2 in one side nor by 3."""
    q, k, v, sel, keep = make_case(batch=1, frames=2, grid=(37, 28), sigma=9, heads=1, head_dim=8)
    check_all_backends(q, k, v, sel, keep, tol32=5e-6, diagonal=True, mean=True, mean_weight="single")


@pytest.mark.parametrize("max_logits", [1, 37, 1000])
def test_reference_chunking_covers_every_query(max_logits):
    q, k, v, sel, keep = make_case(batch=2, frames=3, grid=(5, 7), sigma=4)
    keys = local_keys(k, v, sel.kept, sel.dropped, sums=True)
    out = reference_attention(q, v, own_key_dots(q, k), sel.dropped, keys, diagonal=True, mean=True, count=True, scale=8**-0.5, max_logits=max_logits)
    torch.testing.assert_close(out, dense_sga(q, k, v, keep, count=True), atol=1e-12, rtol=1e-10)


def test_nothing_dropped_is_plain_attention():
    q, k, v, sel, _ = make_case(batch=2, frames=3, grid=(5, 7), sigma=1)
    assert sel.num_dropped == 0
    for backend in ("reference", "sdpa"):
        out = subsampled_attention(q, k, v, sel.kept, sel.dropped, backend=backend, mean_weight="count")
        torch.testing.assert_close(out, torch.nn.functional.scaled_dot_product_attention(q, k, v), atol=1e-12, rtol=0)


@pytest.mark.parametrize("backend", ["reference", "sdpa", "auto"])
def test_bfloat16_within_stated_tolerance(backend):
    """bf16 inputs (merged in float32) stay within 8e-3 (about two bf16 steps at the output scale) of the float64 result on the same inputs."""
    q, k, v, sel, keep = make_case(batch=2, frames=3, grid=(5, 7), sigma=4, head_dim=16)
    qb, kb, vb = (t.bfloat16() for t in (q, k, v))
    expected = dense_sga(qb.double(), kb.double(), vb.double(), keep, count=True)
    out = subsampled_attention(qb, kb, vb, sel.kept, sel.dropped, mean_weight="count", backend=backend)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.double(), expected, atol=8e-3, rtol=0)


def test_each_term_moves_the_output_beyond_the_tolerance():
    """The float32 tolerance above (2e-6) is far below the effect of every term, so a wrong
    or missing term cannot pass."""
    q, k, v, sel, keep = make_case(batch=2, frames=3, grid=(5, 7), sigma=4)
    full = dense_sga(q, k, v, keep, count=True)
    for flags in (dict(diagonal=False), dict(mean=False)):
        changed = subsampled_attention(q, k, v, sel.kept, sel.dropped, mean_weight="count", backend="sdpa", **flags)
        assert (changed - full).abs().max() > 1e-2


def test_bad_arguments_are_named():
    q, k, v, sel, _ = make_case(batch=1, frames=2, grid=(4, 4), sigma=4)
    with pytest.raises(ValueError, match="backend must be one of"):
        subsampled_attention(q, k, v, sel.kept, sel.dropped, backend="triton")
    with pytest.raises(ValueError, match="mean_weight must be one of 'single', 'count'"):
        subsampled_attention(q, k, v, sel.kept, sel.dropped, mean_weight="sum")
    with pytest.raises(ValueError, match="share one floating dtype"):
        subsampled_attention(q, k.float(), v, sel.kept, sel.dropped)
    with pytest.raises(ValueError, match="share one shape"):
        subsampled_attention(q, k[:, :, :-1], v, sel.kept, sel.dropped)
    with pytest.raises(ValueError, match="kept is on meta"):
        subsampled_attention(q, k, v, sel.kept.to("meta"), sel.dropped)
    with pytest.raises(ValueError, match="dropped must be a bool mask"):
        subsampled_attention(q, k, v, sel.kept, sel.dropped[:-1])


def test_unavailable_backend_is_refused_with_the_reason():
    q, k, v, sel, _ = make_case(batch=1, frames=2, grid=(4, 4), sigma=4)
    with pytest.raises(BackendUnavailable, match="backend 'flash_attn' cannot run on cpu torch.float64"):
        subsampled_attention(q, k, v, sel.kept, sel.dropped, backend="flash_attn")


class _Copies(torch.overrides.TorchFunctionMode):
    """Counts the calls that copy keys: ``torch.cat`` and ``index_select``."""

    def __init__(self):
        super().__init__()
        self.cats = self.gathers = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        self.cats += func is torch.cat
        self.gathers += func in (torch.index_select, torch.Tensor.index_select)
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("mean_weight", MEAN_WEIGHTS)
def test_the_kept_keys_are_gathered_once_a_call_and_never_copied(mean_weight):
    """Each chunk of queries attends to the one gathered set of kept keys and values: the
    mean column merges in closed form, so no second set (kept keys and the mean key joined)
    is made, once a call or once a chunk."""
    layout = Layout(batch=1, frames=3, grid=(4, 6), specials=2)
    sel = select_tokens(layout, (2, 2), (), "grid", "cpu")
    q, k, v = (torch.randn(1, 2, layout.num_tokens, 8) for _ in range(3))
    for chunk, calls in ((layout.num_tokens, 1), (7, -(-layout.num_tokens // 7))):
        with _Copies() as copies:
            pieces = list(subsampled_attention_chunks(q, k, v, sel.kept, sel.dropped, chunk=chunk, mean_weight=mean_weight, backend="sdpa"))
        assert len(pieces) == calls and (copies.cats, copies.gathers) == (0, 2), (chunk, copies.cats, copies.gathers)


@pytest.mark.parametrize("flags", [dict(diagonal=True, mean=True, mean_weight="single"), dict(diagonal=False, mean=True, mean_weight="count")])
def test_the_merged_output_is_laid_out_as_the_projection_reads_it(flags):
    """The fused path's merged output is [B, T, heads, D] in memory, so the output
    projection's ``transpose(1, 2).reshape(B, T, C)`` is a view, not a copy; under autograd
    (which takes no ``out=``) it is made as any product is, with the same values."""
    q, k, v, sel, _ = make_case(batch=2, frames=2, grid=(4, 6), sigma=4, heads=3)
    q, k, v = q.float(), k.float(), v.float()
    with torch.no_grad():
        out = subsampled_attention(q, k, v, sel.kept, sel.dropped, backend="sdpa", **flags)
    assert out.transpose(1, 2).is_contiguous()
    q.requires_grad_(True)
    with_grad = subsampled_attention(q, k, v, sel.kept, sel.dropped, backend="sdpa", **flags)
    assert with_grad.requires_grad and torch.equal(with_grad.detach(), out)


# ---- the fused CUDA kernel the card supports (issue 38), on a faked card -----------------------

CUDA = torch.device("cuda")


@pytest.fixture()
def card(monkeypatch):
    """``card(major, minor)``: a CUDA card of that compute capability, as the kernel choice sees it."""
    def fake(major, minor):
        monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (major, minor))
    return fake


@pytest.mark.parametrize("capability,dtype,head_dim,kernel", [
    ((7, 5), torch.float16, 64, "memory-efficient"),  # T4, VGGT's demo in fp16: flash needs sm80
    ((7, 0), torch.float16, 64, "memory-efficient"),  # V100
    ((8, 0), torch.float16, 512, "memory-efficient"),  # past flash's head dims
    ((9, 0), torch.bfloat16, 64, "flash"),
    ((8, 6), torch.float16, 256, "flash"),
    ((9, 0), torch.float32, 64, "memory-efficient"),
    ((7, 5), torch.float32, 30, "memory-efficient"),  # float32 before sm80: no alignment
    ((7, 5), torch.bfloat16, 64, None),  # no bf16 kernel before Ampere
    ((9, 0), torch.float16, 60, None),  # half precision needs a multiple of 8
])
def test_the_cuda_kernel_is_what_the_card_supports(card, capability, dtype, head_dim, kernel):
    from avggt.kernels.lse import sdpa_cuda_kernel

    card(*capability)
    choice, why = sdpa_cuda_kernel(CUDA, dtype, head_dim)
    assert choice == kernel
    assert (choice == "flash") == (why == "") and (choice is None) == ("memory-efficient:" in why)


def test_a_disabled_flash_kernel_is_not_picked(card, monkeypatch):
    from avggt.kernels.lse import sdpa_cuda_kernel

    card(9, 0)
    monkeypatch.setattr(torch.backends.cuda, "flash_sdp_enabled", lambda: False)
    assert sdpa_cuda_kernel(CUDA, torch.bfloat16, 64) == ("memory-efficient", "flash: disabled (torch.backends.cuda.enable_flash_sdp)")
    monkeypatch.setattr(torch.backends.cuda, "mem_efficient_sdp_enabled", lambda: False)
    assert sdpa_cuda_kernel(CUDA, torch.bfloat16, 64)[0] is None


def test_auto_falls_back_to_reference_where_no_cuda_kernel_fits(card):
    """Before issue 38 'sdpa' said CUDA always works: bf16 on a T4 then failed inside the op."""
    from avggt.kernels import resolve_backend

    card(7, 5)
    with pytest.warns(UserWarning, match="bfloat16 on sm75.*slower reference backend"):
        assert resolve_backend("auto", "cuda", torch.bfloat16) == "reference"
    with pytest.raises(BackendUnavailable, match="backend 'sdpa' cannot run on cuda torch.bfloat16: flash: needs"):
        resolve_backend("sdpa", "cuda", torch.bfloat16)
    assert resolve_backend("auto", "cuda", torch.float16) == "sdpa"
    card(9, 0)
    with pytest.warns(UserWarning, match="a multiple of 8, got 60"):
        assert resolve_backend("auto", "cuda", torch.float16, head_dim=60) == "reference"


def test_flash_attn_package_needs_ampere_and_its_head_dims(card, monkeypatch):
    from avggt.kernels import lse

    monkeypatch.setattr(lse, "_HAS_FLASH_ATTN", True)
    card(7, 5)
    assert "sm80" in lse.flash_attn_support(CUDA, torch.float16)
    card(9, 0)
    assert lse.flash_attn_support(CUDA, torch.bfloat16, 64) is None
    assert "at most 256" in lse.flash_attn_support(CUDA, torch.bfloat16, 512)
