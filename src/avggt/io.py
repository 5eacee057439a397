"""Loading what a user has on disk (images, weights, the upstream model classes) and writing results."""

from __future__ import annotations

import glob
import importlib
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")


@dataclass(frozen=True)
class Family:
    """What the command line needs to know about a model family: where its upstream class
    lives, how to install it, the patch size its images need, and the state-dict keys that
    identify its checkpoints (so a checkpoint of another family is named before loading)."""

    name: str
    module: str
    cls: str
    install: str
    key_marks: tuple[str, ...]  # a checkpoint is this family's if it has keys starting with each
    patch: int = 14
    width: int = 518
    hub_id: str = ""


FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("vggt", "vggt.models.vggt", "VGGT", "pip install git+https://github.com/facebookresearch/vggt",
           ("aggregator.global_blocks.",), hub_id="facebook/VGGT-1B"),
    Family("pi3", "pi3.models.pi3", "Pi3", "pip install git+https://github.com/yyfz/Pi3",
           ("decoder.", "register_token"), hub_id="yyfz233/Pi3"),
    Family("pi3x", "pi3.models.pi3x", "Pi3X", "pip install git+https://github.com/yyfz/Pi3",
           ("decoder.", "register_token", "metric_token"), hub_id="yyfz233/Pi3X"),
    Family("vggt_omega", "vggt_omega.models", "VGGTOmega", "pip install git+https://github.com/facebookresearch/vggt-omega",
           ("aggregator.inter_frame_blocks.",), patch=16, width=512, hub_id="facebook/VGGT-Omega"),
    Family("da3", "depth_anything_3.model.da3", "DepthAnything3Net",
           "pip install --no-deps depth-anything-3 && pip install addict omegaconf",
           ("backbone.pretrained.blocks.", "backbone.pretrained.camera_token"), hub_id="depth-anything/DA3-LARGE"),
    Family("mapanything", "mapanything.models", "MapAnything", "pip install git+https://github.com/facebookresearch/map-anything",
           ("info_sharing.self_attention_blocks.",), hub_id="facebook/map-anything"),
)}
UPSTREAM = {name: (f.module, f.cls, f.install) for name, f in FAMILIES.items()}  # family -> (module, class, install)
DA3_PRESETS = {384: "da3-small", 768: "da3-base", 1024: "da3-large", 1536: "da3-giant"}  # backbone width -> preset
RANDOM = "random"


def family(name: str) -> Family:
    """The :class:`Family` called ``name``, or a clear error listing the accepted names."""
    if name not in FAMILIES:
        raise ValueError(f"model must be one of {', '.join(FAMILIES)}; got {name!r}")
    return FAMILIES[name]


def model_class(family_name: str, override: str | None = None) -> type[nn.Module]:
    """The installed upstream class for ``family_name``, or ``override`` given as ``module:Class``."""
    if override is None:
        module_name, class_name, install = UPSTREAM[family(family_name).name]
    else:
        module_name, _, class_name = override.partition(":")
        install = f"make sure '{module_name}' is importable"
        if not class_name:
            raise ValueError(f"--model-class must look like 'package.module:Class'; got {override!r}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ImportError(f"cannot import {module_name} for model {family_name!r} ({err}); {install}") from None
    if not hasattr(module, class_name):
        raise ImportError(f"{module_name} has no class {class_name}")
    return getattr(module, class_name)


def _strip_prefix(keys: list[str]) -> str:
    """``"model."`` when every key carries it (Depth Anything 3's hub checkpoints wrap the net)."""
    return "model." if keys and all(k.startswith("model.") for k in keys) else ""


def checkpoint_family(keys: list[str]) -> str | None:
    """The family whose key marks ``keys`` carry (the most specific one), or ``None``."""
    prefix = _strip_prefix(keys)
    keys = [k[len(prefix):] for k in keys]
    found = [f for f in FAMILIES.values() if all(any(k.startswith(m) for k in keys) for m in f.key_marks)]
    return max(found, key=lambda f: len(f.key_marks)).name if found else None


def check_checkpoint_family(keys: list[str], family_name: str, source: str) -> None:
    """Refuse a checkpoint whose keys identify another family, naming it (pi3 and pi3x count as one)."""
    found = checkpoint_family(keys)
    group = {"pi3x": "pi3"}
    if found is not None and group.get(found, found) != group.get(family_name, family_name):
        mark = FAMILIES[found].key_marks[0]
        raise ValueError(f"weights {source!r} are a {found} checkpoint (keys such as '{mark}*'), not {family_name}: "
                         f"run with --model {found}")


def find_images(spec: str | Path | list[str | Path]) -> list[Path]:
    """Image files of a folder (sorted by name), of a glob pattern, or of a list of files and
    patterns (what a shell makes of an unquoted glob); a video file is returned as itself."""
    specs = list(spec) if isinstance(spec, (list, tuple)) else [spec]
    files: list[Path] = []
    for item in specs:
        path = Path(item)
        if path.is_dir():
            files += sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        elif path.is_file():
            files.append(path)
        else:
            files += sorted(Path(p) for p in glob.glob(str(item)) if Path(p).suffix.lower() in IMAGE_SUFFIXES)
    videos = [f for f in files if f.suffix.lower() in VIDEO_SUFFIXES]
    if videos and len(files) > 1:
        raise ValueError(f"give one video or images, not both / several videos; got {len(files)} inputs including {videos[0]}")
    if not files:
        shown = ", ".join(map(str, specs)) if len(specs) > 1 else repr(str(specs[0]))
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) or video ({', '.join(VIDEO_SUFFIXES)}) found at {shown}")
    return files


def is_video(files: list[Path]) -> bool:
    return len(files) == 1 and files[0].suffix.lower() in VIDEO_SUFFIXES


def read_video(path: str | Path, every: int = 1, max_frames: int | None = None) -> list[Any]:
    """Every ``every``-th frame of a video (at most ``max_frames``) as RGB PIL images, decoded
    with PyAV (the ``video`` extra: FFmpeg's decoders in a wheel, no system FFmpeg needed)."""
    from .datasets import sample_frames

    sample_frames(1, every, max_frames)  # checks every and max_frames
    try:
        import av
    except ImportError:
        raise ImportError("reading a video needs PyAV: pip install 'avggt[video]'") from None
    frames = []
    try:
        with av.open(str(path)) as container:
            for i, frame in enumerate(container.decode(video=0)):
                if i % every == 0:
                    frames.append(frame.to_image())
                    if max_frames is not None and len(frames) >= max_frames:
                        break
    except (av.error.FFmpegError, ValueError, IndexError) as err:
        raise ValueError(f"cannot read video {path}: {err}") from None
    if not frames:
        raise ValueError(f"video {path} has no frames")
    return frames


def load_inputs(
    spec: str | Path | list[str | Path], width: int = 518, patch: int = 14, every: int = 1, max_frames: int | None = None
) -> tuple[torch.Tensor, list[str], int]:
    """``[S, 3, H, W]`` images of a folder, glob, list of files or one video, taking every
    ``every``-th frame / image and at most ``max_frames``; also the frames' names (a video's
    frames are ``<video>_<index>.png``) and how many frames or images there were to choose from
    (a video's: those decoded)."""
    from .datasets import sample_frames

    files = find_images(spec)
    if is_video(files):
        opened = read_video(files[0], every, max_frames)
        names = [f"{files[0].stem}_{i * every:06d}.png" for i in range(len(opened))]
        return images_to_tensor(opened, names, width, patch), names, len(opened)
    chosen = [files[i] for i in sample_frames(len(files), every, max_frames)]
    return load_images(chosen, width, patch), [f.name for f in chosen], len(files)


def load_images(files: list[Path], width: int = 518, patch: int = 14) -> torch.Tensor:
    """``[S, 3, H, W]`` in [0, 1]: each image resized to ``width`` with the height scaled
    to keep its aspect and rounded to a multiple of ``patch``, then centre-cropped to at most
    ``width`` rows (the upstream demos' "crop" preprocessing). All inputs must share one size."""
    try:
        from PIL import Image
    except ImportError:
        raise ImportError("reading images needs Pillow: pip install pillow") from None
    check_width(width, patch)
    opened = []
    for f in files:
        try:
            opened.append(Image.open(f).convert("RGB"))
        except Exception as err:  # noqa: BLE001 - PIL raises many kinds
            raise ValueError(f"cannot read image {f}: {err}") from None
    return images_to_tensor(opened, [Path(f).name for f in files], width, patch)


def check_width(width: int, patch: int = 14) -> None:
    if width <= 0 or width % patch:
        raise ValueError(f"width must be a positive multiple of {patch} (the model's patch size); got {width}")


def images_to_tensor(opened: list[Any], names: list[str], width: int = 518, patch: int = 14) -> torch.Tensor:
    """PIL images of one size -> ``[S, 3, H, W]`` as :func:`load_images` describes."""
    from PIL import Image

    check_width(width, patch)
    sizes = {im.size for im in opened}
    if len(sizes) > 1:
        listing = ", ".join(f"{n} {im.size[0]}x{im.size[1]}" for n, im in zip(names, opened))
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
WEIGHT_SUFFIXES = (".safetensors", ".pt", ".pth", ".bin")


class HubUnreachable(ConnectionError):
    """The Hugging Face hub could not be reached and the files are not in the local cache."""


def _offline_advice(repo_id: str, why: str) -> str:
    return (f"could not reach the Hugging Face hub for {repo_id!r} ({why}) and its weights are not in the local cache; "
            "pass a local file (--weights path/to/model.safetensors or .pt), or, if the files are cached, "
            "set HF_HUB_OFFLINE=1")


def _hub_reachable(timeout: float = 3.0) -> str | None:
    """``None`` if the hub's host answers a TCP connection within ``timeout`` seconds, else why
    not; skipped (``None``) behind a proxy, where only the proxy can tell. This check takes
    seconds where ``huggingface_hub``'s own retries take most of a minute."""
    import socket
    from urllib.parse import urlparse

    from huggingface_hub import constants

    if any(os.environ.get(v) for v in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy")):
        return None
    url = urlparse(constants.ENDPOINT)
    try:
        socket.create_connection((url.hostname, url.port or (443 if url.scheme == "https" else 80)), timeout=timeout).close()
    except OSError as err:
        return f"{url.hostname}: {err.strerror or err}"
    return None


def _download(spec: str) -> Path:
    """A hub checkpoint: ``owner/repo`` (its ``model.safetensors``, else ``model.pt``) or
    ``owner/repo/file``. The local cache is tried first, so cached weights load offline."""
    from huggingface_hub import constants, hf_hub_download
    from huggingface_hub.errors import EntryNotFoundError, LocalEntryNotFoundError

    parts = spec.split("/")
    repo_id, names = "/".join(parts[:2]), (("/".join(parts[2:]),) if len(parts) > 2 else HUB_FILENAMES)
    for name in names:
        try:
            return Path(hf_hub_download(repo_id=repo_id, filename=name, local_files_only=True))
        except LocalEntryNotFoundError:
            continue
    if constants.HF_HUB_OFFLINE:
        raise HubUnreachable(_offline_advice(repo_id, "HF_HUB_OFFLINE is set"))
    why = _hub_reachable()
    if why is not None:
        raise HubUnreachable(_offline_advice(repo_id, why))
    for name in names:
        try:
            return Path(hf_hub_download(repo_id=repo_id, filename=name))
        except LocalEntryNotFoundError as err:  # a connection error: a subclass of EntryNotFoundError
            raise HubUnreachable(_offline_advice(repo_id, str(err).split(".")[0])) from None
        except EntryNotFoundError:
            continue
    raise FileNotFoundError(f"Hugging Face repository {repo_id!r} has none of {names}; name the file as {repo_id}/FILE")


def weights_path(weights: str | Path) -> Path:
    """The local checkpoint file ``weights`` names: a path, or a Hugging Face id downloaded (or found in the cache)."""
    path = Path(weights)
    if path.is_file():
        return path
    if path.suffix in WEIGHT_SUFFIXES or str(weights).startswith((".", "/", "~")) or path.is_dir() or str(weights).count("/") == 0:
        raise FileNotFoundError(f"weights file {str(weights)!r} does not exist (give a .safetensors / .pt file, "
                                f"a Hugging Face id such as facebook/VGGT-1B, or {RANDOM!r})")
    return _download(str(weights))


def _read_pt(path: Path) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=zipfile.is_zipfile(path))
    except Exception as err:  # noqa: BLE001 - unpickling errors vary
        if not zipfile.is_zipfile(path):
            with open(path, "rb") as fh:
                head = fh.read(8)
            if not head.startswith(b"\x80"):
                raise ValueError(f"{path} is not a PyTorch checkpoint: it is neither the zip archive torch.save writes nor "
                                 f"a pickle (it starts with {head!r}); give a .safetensors file or a state dict saved "
                                 "with torch.save") from None
        raise ValueError(f"{path} is not a plain-tensor checkpoint (read with weights_only=True, which unpickles no "
                         f"code): {type(err).__name__}: {str(err).splitlines()[0][:200]}") from None


def checkpoint_keys(path: Path) -> list[str]:
    """The state-dict keys of a checkpoint file, read without loading its tensors where the format allows."""
    if path.suffix == ".safetensors":
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt") as fh:
                return list(fh.keys())
        except Exception as err:  # noqa: BLE001 - safetensors raises its own error types
            raise ValueError(f"{path} is not a readable safetensors file: {err}") from None
    return list(_state_of(_read_pt(path), path))


def _state_of(state: Any, path: Path) -> dict[str, torch.Tensor]:
    for key in ("model", "state_dict"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict) or not all(torch.is_tensor(v) for v in state.values()):
        raise ValueError(f"{path} does not hold a state dict of tensors (a dict of names to tensors, as "
                         "model.state_dict() returns)")
    return state


def load_state_dict(weights: str | Path) -> dict[str, torch.Tensor]:
    """Weights from a local ``.safetensors`` / ``.pt`` / ``.pth`` file, or from a Hugging Face
    repository id (its ``model.safetensors``, else ``model.pt``, through ``huggingface_hub``;
    ``owner/repo/file`` names the file). ``.pt`` files are read with ``weights_only=True``:
    no arbitrary objects are unpickled. A ``model.`` prefix on every key (Depth Anything 3's
    hub checkpoints) is dropped."""
    path = weights_path(weights)
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            state = load_file(str(path))
        except Exception as err:  # noqa: BLE001 - safetensors raises its own error types
            raise ValueError(f"{path} is not a readable safetensors file: {err}") from None
    elif path.suffix in (".pt", ".pth", ".bin"):
        state = _state_of(_read_pt(path), path)
    else:
        raise ValueError(f"weights must be a .safetensors, .pt or .pth file or a Hugging Face id; got {str(weights)!r}")
    prefix = _strip_prefix(list(state))
    return {k[len(prefix):]: v for k, v in state.items()} if prefix else state


def load_weights(model: nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """``load_state_dict(strict=True)`` with a short message naming what does not fit."""
    result = model.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(
            f"weights {source!r} do not fit {type(model).__name__}: {len(result.missing_keys)} missing keys "
            f"(e.g. {result.missing_keys[:3]}), {len(result.unexpected_keys)} unexpected (e.g. {result.unexpected_keys[:3]})"
        )


def _construct(family_name: str, cls: type[nn.Module], state: dict[str, torch.Tensor] | None) -> nn.Module:
    """An instance of ``cls``: its defaults, except for the upstream classes that need a
    configuration: Depth Anything 3 takes the preset whose width the checkpoint has (large
    for random weights), MapAnything is built from its hub configuration."""
    fam = FAMILIES[family_name]
    upstream = cls.__name__ == fam.cls and (cls.__module__ == fam.module or cls.__module__.startswith(fam.module + "."))
    if upstream and family_name == "da3":
        from depth_anything_3.cfg import create_object, load_config
        from depth_anything_3.registry import MODEL_REGISTRY

        width = None if state is None else state["backbone.pretrained.cls_token"].shape[-1]
        if width is not None and width not in DA3_PRESETS:
            raise ValueError(f"no Depth Anything 3 preset has a backbone {width} wide; known: {DA3_PRESETS}")
        return create_object(load_config(MODEL_REGISTRY[DA3_PRESETS.get(width, "da3-large")]))
    if upstream and family_name == "mapanything":
        raise ValueError("MapAnything is built from its hub configuration: give --weights as its Hugging Face id "
                         "(facebook/map-anything) or a folder holding config.json and model.safetensors")
    model = cls()
    if upstream and family_name == "vggt_omega" and state is None:
        # Its __init__ leaves the layer scales and the key-bias masks (DINOv3's) to the checkpoint, in
        # torch.empty memory (NaN masks: every output NaN); random weights get upstream's own ViT init,
        # which also draws every linear layer, norm and patch embedding again.
        from vggt_omega.models.layers.vision_transformer import init_weights_vit

        model.apply(init_weights_vit)
    return model


def build_model(family_name: str, weights: str | Path, model_class_name: str | None = None) -> tuple[nn.Module, str]:
    """The model ``avggt run`` / ``eval`` / ``analyze`` use, in eval mode without gradients,
    and a sentence saying what it is. ``weights`` is a checkpoint file, a Hugging Face id or
    ``"random"``: the upstream class with random weights where it is installed, else
    avggt's small stand-in (:mod:`avggt.testing`). A checkpoint is checked for its family by
    its keys before the model is built."""
    fam = family(family_name)
    if str(weights) == RANDOM:
        try:
            cls = model_class(fam.name, model_class_name)
        except ImportError as err:
            if model_class_name is not None:
                raise
            from . import testing

            model = testing.build(fam.name)
            why = str(err).split(" (")[0]
            return model.eval().requires_grad_(False), f"avggt's small stand-in {fam.name} ({type(model).__module__}.{type(model).__name__}) with random weights: {why}"
        if fam.name == "mapanything" and model_class_name is None:
            from . import testing

            model = testing.build(fam.name)
            return model.eval().requires_grad_(False), ("avggt's small stand-in mapanything with random weights: "
                                                        "upstream MapAnything needs its hub configuration to be built")
        model = _construct(fam.name, cls, None)
        return model.eval().requires_grad_(False), f"{cls.__module__}.{cls.__name__} with random weights"
    cls = model_class(fam.name, model_class_name)
    path = Path(weights)
    if fam.name == "mapanything" and model_class_name is None and (path.is_dir() or not path.suffix):
        model = cls.from_pretrained(str(weights))
        return model.eval().requires_grad_(False), f"{cls.__module__}.{cls.__name__} from {weights}"
    path = weights_path(weights)
    keys = checkpoint_keys(path)
    check_checkpoint_family(keys, fam.name, str(weights))
    state = load_state_dict(path)
    model = _construct(fam.name, cls, state)
    load_weights(model, state, str(weights))
    return model.eval().requires_grad_(False), f"{cls.__module__}.{cls.__name__} from {path}"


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
