"""Fused attention that also returns the log-sum-exp: the one place that wraps private ops.

``sdpa`` uses PyTorch's own kernels (CPU flash attention; on CUDA the flash kernel, which
is FlashAttention-2, for half precision and the memory-efficient kernel otherwise);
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


def sdpa_support(device: torch.device, dtype: torch.dtype) -> str | None:
    """``None`` if the ``sdpa`` backend can run, else the reason it cannot. On ``meta``
    (planning a run without data) it runs the CPU op's meta kernel, which counts the same FLOPs."""
    if device.type in ("cpu", "meta"):
        return None if _aten("_scaled_dot_product_flash_attention_for_cpu") else "this PyTorch has no CPU flash-attention op"
    if device.type == "cuda":
        if dtype == torch.float64:
            return "PyTorch's fused CUDA attention has no float64 kernel"
        if _aten("_scaled_dot_product_efficient_attention") is None:
            return "this PyTorch has no memory-efficient attention op"
        return None
    return f"no fused attention op with log-sum-exp for device type {device.type!r}"


def flash_attn_support(device: torch.device, dtype: torch.dtype) -> str | None:
    if not _HAS_FLASH_ATTN:
        return "the flash_attn package is not installed"
    if device.type != "cuda" or dtype not in _HALF:
        return f"flash_attn needs CUDA tensors in float16 or bfloat16, got {device.type} {dtype}"
    return None


def sdpa_with_lse(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    if q.device.type in ("cpu", "meta"):
        return _aten("_scaled_dot_product_flash_attention_for_cpu")(q, k, v, 0.0, False, scale=scale)
    use_flash = q.dtype in _HALF and q.shape[-1] <= 256 and torch.backends.cuda.flash_sdp_enabled()
    if use_flash and _aten("_scaled_dot_product_flash_attention") is not None:
        out = _aten("_scaled_dot_product_flash_attention")(q, k, v, 0.0, False, False, scale=scale)
        return out[0], out[1]
    out = _aten("_scaled_dot_product_efficient_attention")(q, k, v, None, True, 0.0, False, scale=scale)
    # The memory-efficient kernel pads the log-sum-exp along the query axis.
    return out[0], out[1][..., : q.shape[-2]]


def flash_attn_with_lse(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    from flash_attn import flash_attn_func

    out, lse, _ = flash_attn_func(
        q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), softmax_scale=scale, return_attn_probs=True
    )
    return out.transpose(1, 2), lse
