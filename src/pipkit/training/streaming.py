"""What streaming inference keeps between steps: the BEV states of the last frames, by sample token."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping
from typing import Any

import torch

from pipkit.models.output import BEVStream


class StreamMemory:
    """The BEV states of the last frames inference saw, by sample token: what streaming needs
    across test / predict steps (BEVFormer's ``prev_frame_info``, kept outside the model).

    A batch streams when, for every sample, the frame its history names before the current one
    (``meta["frame_tokens"][-2]``, ``history_stride`` key frames back) is a real frame
    (``history_valid[-2]``) whose state is stored; the pose that carries the state over is the batch's own
    ``ego_from_past[:, -2]``. Otherwise the batch falls back to the window: a scene's first frame (its
    history is padding), a gap in the key frames, a new scene, a shuffled loader, or a batch of B > 1 in
    time order (sample i + 1 needs sample i, which is computed in the same step: the inference loaders
    give batches of 1 when streaming, as BEVFormer tests one sample per GPU). The last
    ``history_stride * B`` states are kept, enough for a stride of ``history_stride`` in time order.

    A scene's first frame recomputes its padded window (its own frame repeated), the input the model saw
    there in training; BEVFormer's test mode starts a scene with no previous BEV instead. Ours keeps the
    first frame's outputs equal to those of ``streaming=false``.

    Args:
        capacity_per_sample: states kept per sample of a batch (the model's ``history_stride``).
    """

    def __init__(self, capacity_per_sample: int) -> None:
        self.capacity_per_sample = int(capacity_per_sample)
        self._states: OrderedDict[str, torch.Tensor] = OrderedDict()
        self.streamed = 0
        """Samples computed by streaming since the last :meth:`clear`."""
        self.recomputed = 0
        """Samples computed over their whole window since the last :meth:`clear`."""

    def clear(self) -> None:
        """Forget every state and zero the counts (each test / predict epoch starts with this)."""
        self._states.clear()
        self.streamed = self.recomputed = 0

    def previous(self, metas: list[Mapping[str, Any]]) -> BEVStream | None:
        """The batch's stream (every sample's previous state, stacked), or None to recompute it."""
        states = []
        for meta in metas:
            tokens, valid = meta.get("frame_tokens") or [], meta.get("history_valid") or []
            if len(tokens) < 2 or len(valid) < 2 or not valid[-2] or tokens[-2] == meta.get("sample_token"):
                return None
            state = self._states.get(tokens[-2])
            if state is None:
                return None
            states.append(state)
        return BEVStream(torch.stack(states))

    def store(self, metas: list[Mapping[str, Any]], stream: BEVStream, streamed: bool) -> None:
        """Keep each sample's state under its token, forgetting the oldest beyond the capacity."""
        for meta, state in zip(metas, stream.bev, strict=True):
            token = meta.get("sample_token")
            if token is None:
                continue
            self._states[token] = state.detach()
            self._states.move_to_end(token)
        while len(self._states) > self.capacity_per_sample * max(1, len(metas)):
            self._states.popitem(last=False)
        if streamed:
            self.streamed += len(metas)
        else:
            self.recomputed += len(metas)


__all__ = ["StreamMemory"]
