"""Modules that read across frames, in the frame-parallel mode: a head on every frame's
special tokens, and an attention avggt leaves as it is; each gathers what the other shards
hold (few tokens a frame) and returns its own frames' part."""

from __future__ import annotations

import torch.nn.functional as F

from ...context import STATE
from ...kernels import KeySet


class GatheredSpecialsHead:
    """A head across frames on the special tokens of the last trunk output (VGGT's camera
    head): in the frame-parallel mode it runs on those tokens of the whole sequence,
    gathered from every process (a few tokens a frame), and returns this process's frames."""

    def forward(self, aggregated_tokens_list, *args, **kwargs):
        shard = STATE.shard_of(self._avggt_state.adapter.entry())
        if shard is None:
            return super().forward(aggregated_tokens_list, *args, **kwargs)
        specials = self._avggt_state.adapter.specials()
        last = shard.gather_frames(aggregated_tokens_list[-1][:, :, :specials].contiguous())
        out = super().forward([None] * (len(aggregated_tokens_list) - 1) + [last], *args, **kwargs)
        return shard.local_frames(out)


class CrossFrameAttention:
    """An attention across frames that avggt leaves as it is (VGGT-Omega's register layers,
    where only special tokens attend across frames): unchanged in one process; in the
    frame-parallel mode its queries attend to the keys and values of every shard."""

    def forward(self, x, *args, **kwargs):
        call = STATE.call
        if call is None or call.shard is None or call.state is not self._avggt_state:
            return super().forward(x, *args, **kwargs)
        adapter = call.state.adapter
        pos = adapter.bind(lambda: f"cross-frame layer ({type(self).__name__})", "attention", args, kwargs)
        q, k, v = adapter.attention_qkv(self, x, pos)
        keys = call.shard.combine_keys(KeySet(k, v, 0))
        out = F.scaled_dot_product_attention(q, keys.keys, keys.values, scale=self.scale)
        return self.proj_drop(self.proj(out.transpose(1, 2).reshape(x.shape[0], x.shape[1], -1)))

