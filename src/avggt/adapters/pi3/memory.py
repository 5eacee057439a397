"""pi3's and Pi3X's memory plans, and pi3's forward after the trunk a chunk of frames at a time."""

from __future__ import annotations

import contextlib

import torch
from torch import nn

from ...memory.chunks import Pieces, row_chunks
from ...memory.offers import disposable
from ...memory.pieces import FrameChunked, FrameChunkedReader, block_swaps, chunking, module_store
from ...memory.plan import MemoryPlan
from ...modes import CHUNKED_MODES, MEMORY_MODES, STORING_MODES

PI3_DECODERS = ("point_decoder", "conf_decoder", "camera_decoder")
PI3_HEADS = ("point_head", "conf_head", "camera_head")


def _widened(t: torch.Tensor) -> torch.Tensor:
    """A half-precision head input in float32, as pi3's forward widens them (``.float()``)."""
    return t.float() if t.dtype in (torch.float16, torch.bfloat16) else t


class Pi3FramesForward:
    """pi3's forward in the chunked modes. Upstream's runs each of its point / confidence /
    camera decoders on every frame before any head and holds all three outputs, widened to
    float32, at once: about twice the trunk output again. Here the encoder runs a chunk of
    ``chunk_frames`` frames at a time (each chunk of images moved to the device and
    normalised as it is read, so the images may stay in host memory), then the
    trunk, then, a chunk of frames at a time, the three decoders, the heads (with CUDA
    autocast off, in float32, as upstream's) and the world points, written into the
    outputs as they come: the same operations on the same rows."""

    def _avggt_encoded(self, frames: torch.Tensor) -> tuple[torch.Tensor, bool]:
        """The encoder's patch tokens, and whether they are this forward's own buffer (in
        pieces) rather than the encoder's output itself (one piece), which a hook may hold."""
        encoded = Pieces(frames.shape[0], 0)
        store = module_store(self, chunking(self))
        for rows in row_chunks(frames.shape[0], self._avggt_state.config.chunk_frames):
            out = self.encoder((store.to_device(frames[rows], self) - self.image_mean) / self.image_std, is_training=True)
            piece = out["x_norm_patchtokens"] if isinstance(out, dict) else out
            encoded.add(rows, piece)
        result = encoded.result()
        return result, result is not piece

    def _avggt_heads(self, hidden: torch.Tensor, pos: torch.Tensor, H: int, W: int) -> dict[str, torch.Tensor]:
        start, p = self.patch_start_idx, self.patch_size
        out = Pieces(hidden.shape[0], 0)
        for rows in row_chunks(hidden.shape[0], self._avggt_state.config.chunk_frames):
            point, conf, camera = (d(hidden[rows], xpos=pos[rows])[:, start:] for d in (self.point_decoder, self.conf_decoder, self.camera_decoder))
            with torch.amp.autocast("cuda", enabled=False):
                xy, z = self.point_head([_widened(point)], (H, W)).split([2, 1], dim=-1)
                z = torch.exp(z)
                local_points = torch.cat([xy * z, z], dim=-1)
                conf = self.conf_head([_widened(conf)], (H, W))
                poses = self.camera_head(_widened(camera), H // p, W // p).reshape(-1, 4, 4)
                points = torch.einsum("nij,nhwj->nhwi", poses, torch.cat([local_points, torch.ones_like(z)], dim=-1))[..., :3]
            out.add(rows, dict(points=points, local_points=local_points, conf=conf, camera_poses=poses))
        return out.result()

    def forward(self, imgs):
        if chunking(self) is None:
            return super().forward(imgs)
        B, N, _, H, W = imgs.shape
        encoded, own = self._avggt_encoded(imgs.reshape(B * N, *imgs.shape[2:]))
        with disposable(self, encoded) if own else contextlib.nullcontext():  # the trunk frees its own buffer once read
            hidden, pos = self.decode(encoded, N, H, W)
        return {k: v.reshape(B, N, *v.shape[1:]) for k, v in self._avggt_heads(hidden, pos, H, W).items()}


class Pi3Memory(MemoryPlan):
    """pi3 / Pi3X: the decoder blocks, the encoder per chunk of frames, the point /
    confidence / camera decoders, which read the trunk output, per chunk of frames, and the
    camera head (per-token residual MLPs on every frame's tokens, then a pose a frame) per
    chunk of frames."""

    modes = tuple(MEMORY_MODES)

    def decoders(self) -> list[nn.Module]:
        return [d for name in PI3_DECODERS if isinstance(d := getattr(self.adapter.model, name, None), nn.Module)]

    def check(self, memory: str) -> None:
        super().check(memory)
        if memory in STORING_MODES and not self.decoders():
            raise ValueError(
                f"memory={memory!r} needs pi3's point / confidence / camera decoders to read the stored trunk "
                f"output a chunk at a time, and this {type(self.adapter.model).__name__} has none; use 'chunked'"
            )

    def chunked_swaps(self, memory: str) -> list[tuple[nn.Module, type]]:
        model = self.adapter.model
        swaps = block_swaps(self.adapter, model.decoder)
        swaps.append((model.encoder, FrameChunked))
        swaps += [(d, FrameChunkedReader) for d in self.decoders()]
        if isinstance(camera := getattr(model, "camera_head", None), nn.Module):
            swaps.append((camera, FrameChunked))
        return swaps + self.forward_swaps()

    def frames_from_host(self, memory: str) -> bool:
        return memory in CHUNKED_MODES and bool(self.forward_swaps())

    def forward_swaps(self) -> list[tuple[nn.Module, type]]:
        """pi3's forward a chunk of frames at a time after the trunk (:class:`Pi3FramesForward`),
        where the model has all three decoders and heads (else upstream's forward runs)."""
        model = self.adapter.model
        parts = [getattr(model, name, None) for name in (*PI3_DECODERS, *PI3_HEADS)]
        return [(model, Pi3FramesForward)] if all(isinstance(m, nn.Module) for m in parts) else []


class Pi3XMemory(Pi3Memory):
    """Pi3X: as pi3, but its metric decoder reads the trunk output of every frame at once,
    so that output stays on the device in its own dtype (no ``"offload"`` / ``"bf16"``)."""

    modes = ("all", "heads", "chunked")
    why_not = "Pi3X's metric decoder reads the trunk output of all frames at once, so it cannot be stored elsewhere and streamed back per chunk"

    def forward_swaps(self) -> list[tuple[nn.Module, type]]:
        """None: Pi3X's forward (its conditions and metric decoder) runs as upstream's."""
        return []


