"""Loading what a user has on disk (images, weights, the upstream model classes) and writing results."""

from __future__ import annotations

import glob
import importlib
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")

# family -> (module, class, how to install it)
UPSTREAM = {
    "vggt": ("vggt.models.vggt", "VGGT", "pip install git+https://github.com/facebookresearch/vggt"),
    "pi3": ("pi3.models.pi3", "Pi3", "pip install git+https://github.com/yyfz/Pi3"),
    "pi3x": ("pi3.models.pi3x", "Pi3X", "pip install git+https://github.com/yyfz/Pi3"),
}


def model_class(family: str, override: str | None = None) -> type[nn.Module]:
    """The installed upstream class for ``family``, or ``override`` given as ``module:Class``."""
    if override is None and family not in UPSTREAM:
        raise ValueError(f"model must be one of {sorted(UPSTREAM)}; got {family!r}")
    module_name, class_name, install = UPSTREAM.get(family, (None, None, ""))
    if override is not None:
        module_name, _, class_name = override.partition(":")
        install = f"make sure '{module_name}' is importable"
        if not class_name:
            raise ValueError(f"--model-class must look like 'package.module:Class'; got {override!r}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ImportError(f"cannot import {module_name} for model {family!r} ({err}); {install}") from None
    if not hasattr(module, class_name):
        raise ImportError(f"{module_name} has no class {class_name}")
    return getattr(module, class_name)


def find_images(spec: str | Path) -> list[Path]:
    """Image files of a folder (sorted by name) or of a glob pattern."""
    path = Path(spec)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    elif path.is_file():
        files = [path]
    else:
        files = sorted(Path(p) for p in glob.glob(str(spec)) if Path(p).suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) found at {str(spec)!r}")
    return files


def load_images(files: list[Path], width: int = 518, patch: int = 14) -> torch.Tensor:
    """``[S, 3, H, W]`` in [0, 1]: each image resized to ``width`` with the height scaled
    to keep its aspect and rounded to a multiple of ``patch``, then centre-cropped to at most
    ``width`` rows (the upstream demos' "crop" preprocessing). All inputs must share one size."""
    try:
        from PIL import Image
    except ImportError:
        raise ImportError("reading images needs Pillow: pip install 'avggt[io]'") from None
    if width % patch:
        raise ValueError(f"width must be a multiple of {patch}; got {width}")
    opened = []
    for f in files:
        try:
            opened.append(Image.open(f).convert("RGB"))
        except Exception as err:  # noqa: BLE001 - PIL raises many kinds
            raise ValueError(f"cannot read image {f}: {err}") from None
    sizes = {im.size for im in opened}
    if len(sizes) > 1:
        listing = ", ".join(f"{f.name} {im.size[0]}x{im.size[1]}" for f, im in zip(files, opened))
        raise ValueError(f"images must all have one size; got {len(sizes)} sizes: {listing}")
    (w0, h0), = sizes
    height, top, rows = resize_plan(w0, h0, width, patch)
    frames = []
    for im in opened:
        arr = np.asarray(im.resize((width, height), Image.Resampling.BICUBIC), dtype=np.float32) / 255.0
        frames.append(torch.from_numpy(arr).permute(2, 0, 1))
    return torch.stack(frames).clamp(0, 1)[:, :, top : top + rows]


def resize_plan(w0: int, h0: int, width: int = 518, patch: int = 14) -> tuple[int, int, int]:
    """How :func:`load_images` maps a ``w0 x h0`` image: resized height, first kept row and
    number of kept rows (so ground truth can be mapped the same way)."""
    height = max(patch, round(h0 * width / w0 / patch) * patch)
    rows = min(height, width)
    return height, (height - rows) // 2, rows


HUB_FILENAMES = ("model.safetensors", "model.pt")


def _download(repo_id: str) -> Path:
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import EntryNotFoundError

    for filename in HUB_FILENAMES:
        try:
            return Path(hf_hub_download(repo_id=repo_id, filename=filename))
        except EntryNotFoundError:
            continue
    raise FileNotFoundError(f"Hugging Face repository {repo_id!r} has none of {HUB_FILENAMES}")


def load_state_dict(weights: str | Path) -> dict[str, torch.Tensor]:
    """Weights from a local ``.safetensors`` / ``.pt`` / ``.pth`` file, or from a Hugging Face
    repository id (its ``model.safetensors``, else ``model.pt``, through ``huggingface_hub``).
    ``.pt`` files are read with ``weights_only=True``: no arbitrary objects are unpickled."""
    path = Path(weights)
    if not path.exists():
        if path.suffix in (".safetensors", ".pt", ".pth", ".bin") or str(weights).startswith((".", "/")):
            raise FileNotFoundError(f"weights file {str(weights)!r} does not exist")
        path = _download(str(weights))
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except Exception as err:  # noqa: BLE001 - safetensors raises its own error types
            raise ValueError(f"{path} is not a readable safetensors file: {err}") from None
    if path.suffix in (".pt", ".pth", ".bin"):
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # noqa: BLE001 - unpickling errors vary
            raise ValueError(f"{path} is not a plain-tensor checkpoint (read with weights_only=True): {err}") from None
        for key in ("model", "state_dict"):
            if isinstance(state, dict) and isinstance(state.get(key), dict):
                state = state[key]
        if not isinstance(state, dict) or not all(torch.is_tensor(v) for v in state.values()):
            raise ValueError(f"{path} does not hold a state dict of tensors")
        return state
    raise ValueError(f"weights must be a .safetensors, .pt or .pth file or a Hugging Face id; got {str(weights)!r}")


def load_weights(model: nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """``load_state_dict(strict=True)`` with a short message naming what does not fit."""
    result = model.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(
            f"weights {source!r} do not fit {type(model).__name__}: {len(result.missing_keys)} missing keys "
            f"(e.g. {result.missing_keys[:3]}), {len(result.unexpected_keys)} unexpected (e.g. {result.unexpected_keys[:3]})"
        )


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray) -> None:
    """A binary little-endian PLY of ``points [N, 3]`` with ``colors [N, 3]`` in [0, 1].

    The format is a short header and one packed record per point, so no PLY library is needed.
    """
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    colors = (np.clip(np.asarray(colors, dtype=np.float32).reshape(-1, 3), 0, 1) * 255).round().astype(np.uint8)
    record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    data = np.empty(len(points), dtype=record)
    for i, axis in enumerate("xyz"):
        data[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        data[channel] = colors[:, i]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(data.tobytes())


def to_numpy(outputs: dict[str, Any]) -> dict[str, np.ndarray]:
    return {k: v.detach().float().cpu().numpy() for k, v in outputs.items() if torch.is_tensor(v)}
