"""CUDA autocast's dtype rules on CPU tensors, for a build of torch without CUDA."""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_leaves, tree_map

from ..inference import DTYPES

# CUDA autocast's op lists (torch.amp's "CUDA Ops that can autocast to float16 / float32",
# and the ops that promote to the widest input type), by function name.
_CUDA_LOWER = frozenset(
    "conv1d conv2d conv3d conv_transpose1d conv_transpose2d conv_transpose3d convolution _convolution conv_tbc prelu "
    "addmm addmv addr matmul __matmul__ __rmatmul__ einsum mm mv linear addbmm baddbmm bmm chain_matmul multi_dot "
    "linalg_multi_dot linalg_vecdot scaled_dot_product_attention".split())
_CUDA_FP32 = frozenset(
    "acos asin cosh erfinv exp expm1 log log10 log1p log2 reciprocal rsqrt sinh tan pow __pow__ __rpow__ __rdiv__ "
    "__rtruediv__ softplus layer_norm group_norm rms_norm norm normalize frobenius_norm nuclear_norm cosine_similarity "
    "poisson_nll_loss cosine_embedding_loss nll_loss hinge_embedding_loss kl_div l1_loss smooth_l1_loss huber_loss "
    "mse_loss margin_ranking_loss multilabel_margin_loss soft_margin_loss triplet_margin_loss multi_margin_loss "
    "binary_cross_entropy_with_logits cross_entropy dist pdist cdist renorm logsumexp softmax log_softmax softmin "
    "cumprod cumsum prod sum".split())
_CUDA_PROMOTE = frozenset("addcdiv addcmul atan2 bilinear cross dot vdot grid_sample tensordot index_put scatter_add cat stack index_copy".split())
_CUDA_CAST = _CUDA_LOWER | _CUDA_FP32 | _CUDA_PROMOTE


class CudaAutocast(TorchFunctionMode):
    """``torch.autocast("cuda", dtype)``'s dtype rules on CPU tensors (fake ones included),
    for a build of torch without CUDA, where ``torch.autocast("cuda")`` switches itself off:
    matrix products, convolutions and attention in ``dtype``; layer / group norms, softmax,
    sums, exp / log and the losses in float32; the residual stream stays what the model
    makes it (float32 when a ``dtype`` branch is added to it). Each torch call is cast here
    and then run with CPU autocast off (CPU autocast has other lists: it keeps layer_norm
    and softmax in ``dtype``). Both devices' autocast flags read "enabled" between calls,
    so code that checks them (avggt's kernels cast q/k/v) sees what it would see on CUDA,
    and a region that disables either (upstream heads run in ``autocast("cuda",
    enabled=False)``) turns the rules off, as on CUDA. Ops called with ``dtype=`` and
    float64 tensors are left alone, as CUDA autocast leaves them."""

    _DEVICES = ("cuda", "cpu")

    def __init__(self, dtype: torch.dtype = torch.bfloat16) -> None:
        super().__init__()
        self.dtype = dtype

    def __enter__(self):
        self._saved = [(d, torch.is_autocast_enabled(d), torch.get_autocast_dtype(d)) for d in self._DEVICES]
        for d in self._DEVICES:
            torch.set_autocast_enabled(d, True)
            torch.set_autocast_dtype(d, self.dtype)
        return super().__enter__()

    def __exit__(self, *exc):
        super().__exit__(*exc)
        for d, enabled, dtype in self._saved:
            torch.set_autocast_enabled(d, enabled)
            torch.set_autocast_dtype(d, dtype)

    def _cast(self, name: str, args: tuple, kwargs: dict) -> tuple[tuple, dict]:
        leaves = [t for t in tree_leaves((args, kwargs)) if isinstance(t, torch.Tensor) and t.is_floating_point() and t.dtype != torch.float64]
        if name in _CUDA_LOWER:
            target = self.dtype
        elif name in _CUDA_FP32:
            target = torch.float32
        else:
            if not leaves:
                return args, kwargs
            target = leaves[0].dtype
            for t in leaves[1:]:
                target = torch.promote_types(target, t.dtype)
        if all(t.dtype == target for t in leaves):
            return args, kwargs

        def cast(x: Any) -> Any:
            if isinstance(x, torch.Tensor) and x.is_floating_point() and x.dtype not in (torch.float64, target):
                return x.to(target)
            return x

        return tree_map(cast, args), tree_map(cast, kwargs)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        cpu = torch.is_autocast_enabled("cpu")
        if name in _CUDA_CAST and cpu and torch.is_autocast_enabled("cuda") and kwargs.get("dtype") is None:
            args, kwargs = self._cast(name, args, kwargs)
        torch.set_autocast_enabled("cpu", False)
        try:
            return func(*args, **kwargs)
        finally:
            torch.set_autocast_enabled("cpu", cpu)


def autocast_rules(device: str, dtype: str) -> contextlib.AbstractContextManager:
    """The autocast a run on ``device`` ("cuda" or "cpu") in ``dtype`` traces under."""
    if dtype == "fp32":
        return contextlib.nullcontext()
    if device == "cuda":
        return CudaAutocast(DTYPES[dtype])
    if device == "cpu":
        return torch.autocast("cpu", dtype=DTYPES[dtype])
    raise ValueError(f"device must be 'cuda' or 'cpu'; got {device!r}")
