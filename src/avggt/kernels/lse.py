"""Fused attention that also returns the log-sum-exp: the one place that wraps private ops.

``sdpa`` uses PyTorch's own kernels (CPU flash attention; on CUDA the flash kernel, which
is FlashAttention-2, or the memory-efficient kernel, as :func:`sdpa_cuda_kernel` picks for
the card, dtype and head dim);
``flash_attn`` uses the ``flash_attn`` package. Each returns ``(out [B,H,T,D], lse [B,H,T])``
with ``lse`` in float32 (float64 for float64 inputs on CPU) and natural log.
"""

from __future__ import annotations

import importlib.util

import torch
from torch.utils import flop_counter

_HALF = (torch.float16, torch.bfloat16)
_HAS_FLASH_ATTN = importlib.util.find_spec("flash_attn") is not None  # once: dynamo cannot trace find_spec

_CPU_FLASH = getattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu", None)
if _CPU_FLASH is not None and _CPU_FLASH not in flop_counter.flop_registry:
    # Older PyTorch counts no FLOPs for its CPU flash kernel; count it as the CUDA ones are.
    @flop_counter.register_flop_formula(_CPU_FLASH)
    def _cpu_flash_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
        return flop_counter.sdpa_flop_count(query_shape, key_shape, value_shape)


class BackendUnavailable(ValueError):
    """The requested backend cannot run on these tensors."""


def _aten(name: str):
    return getattr(torch.ops.aten, name, None)


def sdpa_cuda_kernel(device: torch.device, dtype: torch.dtype, head_dim: int | None = None) -> tuple[str | None, str]:
    """Which fused CUDA kernel the ``sdpa`` backend runs on ``device``'s card for ``dtype`` and
    ``head_dim`` (``None``: the check before the tensors are known, any head dim), and why
    not the others. PyTorch's own rules (its ``sdp_utils``), read off the card's compute
    capability, since the private ops are called directly and check nothing first:

    - ``"flash"`` (FlashAttention-2) where ``torch.backends.cuda.flash_sdp_enabled()``, float16
      or bfloat16, sm80 (Ampere) or newer, head dim at most 256 and a multiple of 8;
    - else ``"memory-efficient"`` where ``mem_efficient_sdp_enabled()``, sm50 or newer, float16
      or float32 (bfloat16 from sm80), head dim a multiple of 8 for half precision on sm70+ and
      of 4 for float32 on sm80+;
    - else ``None``: ``backend="auto"`` falls back to ``reference`` (explicit logits, any card)
      with a warning; ``"sdpa"`` named is refused with the reasons.
    """
    major, minor = torch.cuda.get_device_capability(device)
    sm = f"sm{major}{minor}"
    half = dtype in _HALF
    why = []
    if not torch.backends.cuda.flash_sdp_enabled():
        why.append("flash: disabled (torch.backends.cuda.enable_flash_sdp)")
    elif _aten("_scaled_dot_product_flash_attention") is None:
        why.append("flash: this PyTorch has no flash-attention op")
    elif not half or major < 8:
        why.append(f"flash: needs float16 / bfloat16 on sm80 or newer, got {dtype} on {sm}")
    elif head_dim is not None and (head_dim > 256 or head_dim % 8):
        why.append(f"flash: needs a head dim of at most 256, a multiple of 8, got {head_dim}")
    else:
        return "flash", ""
    alignment = (8 if half else 4) if major >= 8 or (major >= 7 and half) else 1
    if not torch.backends.cuda.mem_efficient_sdp_enabled():
        why.append("memory-efficient: disabled (torch.backends.cuda.enable_mem_efficient_sdp)")
    elif _aten("_scaled_dot_product_efficient_attention") is None:
        why.append("memory-efficient: this PyTorch has no memory-efficient attention op")
    elif major < 5 or dtype not in (torch.float16, torch.float32, torch.bfloat16) or (dtype == torch.bfloat16 and major < 8):
        why.append(f"memory-efficient: needs float16 / float32 on sm50 or newer (bfloat16 on sm80), got {dtype} on {sm}")
    elif head_dim is not None and head_dim % alignment:
        why.append(f"memory-efficient: needs a head dim that is a multiple of {alignment} for {dtype} on {sm}, got {head_dim}")
    else:
        return "memory-efficient", "; ".join(why)
    return None, "; ".join(why)


def sdpa_support(device: torch.device, dtype: torch.dtype, head_dim: int | None = None) -> str | None:
    """``None`` if the ``sdpa`` backend can run, else the reason it cannot (on CUDA:
    :func:`sdpa_cuda_kernel`'s rule). On ``meta`` (planning a run without data) it runs the CPU
    op's meta kernel, which counts the same FLOPs."""
    if device.type in ("cpu", "meta"):
        return None if _aten("_scaled_dot_product_flash_attention_for_cpu") else "this PyTorch has no CPU flash-attention op"
    if device.type == "cuda":
        if dtype == torch.float64:
            return "PyTorch's fused CUDA attention has no float64 kernel"
        kernel, why = sdpa_cuda_kernel(device, dtype, head_dim)
        return None if kernel else why
    return f"no fused attention op with log-sum-exp for device type {device.type!r}"


def flash_attn_support(device: torch.device, dtype: torch.dtype, head_dim: int | None = None) -> str | None:
    """``None`` if the ``flash_attn`` package (FlashAttention-2) can run: CUDA, float16 or
    bfloat16, sm80 or newer, head dim at most 256; else the reason."""
    if not _HAS_FLASH_ATTN:
        return "the flash_attn package is not installed"
    if device.type != "cuda" or dtype not in _HALF:
        return f"flash_attn needs CUDA tensors in float16 or bfloat16, got {device.type} {dtype}"
    major, minor = torch.cuda.get_device_capability(device)
    if major < 8:
        return f"flash_attn needs sm80 (Ampere) or newer, got sm{major}{minor}"
    if head_dim is not None and head_dim > 256:
        return f"flash_attn takes a head dim of at most 256, got {head_dim}"
    return None


def sdpa_with_lse(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    if q.device.type in ("cpu", "meta"):
        return _aten("_scaled_dot_product_flash_attention_for_cpu")(q, k, v, 0.0, False, scale=scale)
    kernel, why = sdpa_cuda_kernel(q.device, q.dtype, q.shape[-1])
    if kernel == "flash":
        out = _aten("_scaled_dot_product_flash_attention")(q, k, v, 0.0, False, False, scale=scale)
        return out[0], out[1]
    if kernel is None:
        raise BackendUnavailable(f"backend 'sdpa' cannot run on these CUDA tensors: {why}")
    out = _aten("_scaled_dot_product_efficient_attention")(q, k, v, None, True, 0.0, False, scale=scale)
    # The memory-efficient kernel pads the log-sum-exp along the query axis.
    return out[0], out[1][..., : q.shape[-2]]


def flash_attn_with_lse(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    from flash_attn import flash_attn_func

    out, lse, _ = flash_attn_func(
        q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), softmax_scale=scale, return_attn_probs=True
    )
    return out.transpose(1, 2), lse
