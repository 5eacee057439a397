"""Loading a model: the upstream class of a family, its weights from a file or the Hugging
Face hub (through ``huggingface_hub``; read without unpickling code), or random weights."""

from __future__ import annotations

import importlib
import importlib.util
import os
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from . import testing
from .adapters import registry

RANDOM = "random"


def model_class(family_name: str, override: str | None = None) -> type[nn.Module]:
    """The installed upstream class for ``family_name``, or ``override`` given as ``module:Class``."""
    if override is None:
        upstream = registry.family(family_name).upstream
        module_name, class_name, install = upstream.module, upstream.cls, upstream.install
    else:
        module_name, _, class_name = override.partition(":")
        install = f"make sure '{module_name}' is importable"
        if not class_name:
            raise ValueError(f"--model-class must look like 'package.module:Class'; got {override!r}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        missing = err.name if isinstance(err, ModuleNotFoundError) else None
        lacks = "" if not missing or module_name == missing or module_name.startswith(missing + ".") else (
            f": it imports {missing!r}, which is not installed")  # a dependency of upstream's code, not upstream itself
        raise ImportError(f"cannot import {module_name} for model {family_name!r}{lacks} ({err}); {install}") from None
    if not hasattr(module, class_name):
        raise ImportError(f"{module_name} has no class {class_name}")
    return getattr(module, class_name)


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
    prefix = registry.checkpoint_prefix(list(state))
    return {k[len(prefix):]: v for k, v in state.items()} if prefix else state


def load_weights(model: nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """``load_state_dict(strict=True)`` with a short message naming what does not fit."""
    result = model.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(
            f"weights {source!r} do not fit {type(model).__name__}: {len(result.missing_keys)} missing keys "
            f"(e.g. {result.missing_keys[:3]}), {len(result.unexpected_keys)} unexpected (e.g. {result.unexpected_keys[:3]})"
        )


def construct(family_name: str, cls: type[nn.Module], state: dict[str, torch.Tensor] | None) -> nn.Module:
    """An instance of ``cls``: the family's own construction where ``cls`` is its upstream
    class (:attr:`avggt.adapters.Family.construct`: a preset by the checkpoint's width, a
    hub configuration, upstream's init for random weights), else ``cls()``."""
    fam = registry.family(family_name)
    return fam.construct(cls, state) if fam.is_upstream(cls) else cls()


def random_stand_in_reason(family_name: str, model_class_name: str | None = None) -> str | None:
    """Why ``"random"`` weights build avggt's small stand-in for ``family_name`` instead of its
    upstream class: the family's own reason, or its upstream package not installed at all;
    ``None`` where the upstream class (or ``model_class_name``) is built. A package that is
    installed but fails to import (a dependency of it missing) raises the ImportError naming
    what it lacks: a user who has upstream's code gets its class or that error, never a
    silent substitute."""
    fam = registry.family(family_name)
    if model_class_name is not None:
        return None
    if fam.random_stand_in:
        return fam.random_stand_in
    package = fam.upstream.module.split(".")[0]
    if importlib.util.find_spec(package) is None:
        return f"cannot import {fam.upstream.module}: {package} is not installed ({fam.upstream.install})"
    model_class(fam.name)  # installed: it imports, or the error says why not
    return None


def build_model(family_name: str, weights: str | Path, model_class_name: str | None = None) -> tuple[nn.Module, str]:
    """The model ``avggt run`` / ``eval`` / ``analyze`` use, in eval mode without gradients,
    and a sentence saying what it is. ``weights`` is a checkpoint file, a Hugging Face id or
    ``"random"``: the upstream class with random weights where it is installed, else
    avggt's small stand-in (:mod:`avggt.testing`; when, :func:`random_stand_in_reason`). A
    checkpoint is checked for its family by its keys before the model is built."""
    fam = registry.family(family_name)
    if str(weights) == RANDOM:
        why = random_stand_in_reason(fam.name, model_class_name)
        if why is None:
            cls = model_class(fam.name, model_class_name)
            model = construct(fam.name, cls, None)
            return model.eval().requires_grad_(False), f"{cls.__module__}.{cls.__name__} with random weights"
        model = testing.build(fam.stand_in)
        return model.eval().requires_grad_(False), (f"avggt's small stand-in {fam.name} ({type(model).__module__}."
                                                    f"{type(model).__name__}) with random weights: {why}")
    cls = model_class(fam.name, model_class_name)
    path = Path(weights)
    if fam.from_folder and model_class_name is None and (path.is_dir() or not path.suffix):
        model = cls.from_pretrained(str(weights))
        return model.eval().requires_grad_(False), f"{cls.__module__}.{cls.__name__} from {weights}"
    path = weights_path(weights)
    keys = checkpoint_keys(path)
    registry.check_checkpoint_family(keys, fam.name, str(weights))
    state = load_state_dict(path)
    model = construct(fam.name, cls, state)
    load_weights(model, state, str(weights))
    return model.eval().requires_grad_(False), f"{cls.__module__}.{cls.__name__} from {path}"
