"""Many streams' due blocks computed together: one model call per stage for the whole batch.

A block goes through five stages (runtime/streaming.py, BlockPlan): the Whisper step, the adapter, the
viseme decoder, the motion decoder, and the closures (compose). `run_blocks` takes every stream with due
blocks and runs one block of each per round, stage by stage:

* the Whisper step: blocks whose step has the same shape (mel frames, new frames; true of every block
  of one setting once a stream is past its first block) run in one call of whisper_stream_batch.onnx,
  each stream's kept keys/values padded to the longest and masked (a padded key's softmax weight is 0);
* the adapter: its convolutions reach 4 frames, and a block's input carries ADAPTER_CONTEXT (6) frames of
  context on each side, so blocks are concatenated along time into one call of audio_encoder.onnx: a
  block's own frames never see a neighbour's. A block whose context is cut (a stream's first and last
  blocks) runs alone, where the graph's zero padding is what it sees offline too;
* the viseme decoder runs per stream: its state (a KV cache of up to 60 s) is each stream's own;
* the motion decoder is per frame: the blocks of streams in one style are concatenated into one call;
* the closures and the bookkeeping are per stream.

So a batch gives each stream the frames it gets alone (tests/test_stream_batching.py: <= 1e-4, measured
about 1e-6; only summation order differs). A stream with several due blocks (a long chunk) takes one per
round, in order.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .streaming import ADAPTER_CONTEXT, AnimationStream, BlockPlan, FrameBlock
from .whisper_stream import WhisperCall


@dataclass
class BatchStats:
    """The calls a `run_blocks` made: the number of blocks in each call, per stage."""

    whisper: list[int] = field(default_factory=list)
    adapter: list[int] = field(default_factory=list)
    motion: list[int] = field(default_factory=list)

    def add(self, other: BatchStats) -> None:
        self.whisper += other.whisper
        self.adapter += other.adapter
        self.motion += other.motion


def run_blocks(
    streams: Sequence[AnimationStream], batch: bool = True, stats: BatchStats | None = None
) -> list[list[FrameBlock]]:
    """Every due block of each stream (after their `feed` / `end`), in order; with batch=False each stage runs
    per block (the reference the batched calls are tested against)."""
    out: list[list[FrameBlock]] = [[] for _ in streams]
    stats = stats if stats is not None else BatchStats()
    while True:
        plans = [(i, p) for i, p in ((i, s.next_plan()) for i, s in enumerate(streams)) if p is not None]
        if not plans:
            return out
        todo = [p for _, p in plans]
        _encoder(todo, batch, stats)
        _adapter(todo, batch, stats)
        for p in todo:
            p.stream.decode(p)
        _motion(todo, batch, stats)
        for i, p in plans:
            out[i].append(p.stream.complete(p))


def _encoder(plans: list[BlockPlan], batch: bool, stats: BatchStats) -> None:
    cached = [p for p in plans if p.whisper_call is not None]
    for p in plans:
        if p.whisper_call is None:  # the sliding window: the whole encoder per block
            p.whisper = p.stream.animator.whisper_features(p.window_mel)
    if not cached:
        return
    session = cached[0].stream.animator.whisper_stream_batch() if batch else None
    groups: dict[tuple, list[BlockPlan]] = defaultdict(list)
    for p in cached:
        key = p.whisper_call.shape_key() if session is not None and p.whisper_call is not None else (id(p),)
        groups[key].append(p)
    for group in groups.values():
        stats.whisper.append(len(group))
        calls = [p.whisper_call for p in group if p.whisper_call is not None]
        if session is None or len(calls) == 1:  # alone: the single-stream graph reads the kept frames in place
            feats, k, v = calls[0].owner.session.run(None, calls[0].feeds())
            results = [(feats[0], k, v)]
        else:
            results = _whisper_batch(session, calls)
        for p, call, (feats, k, v) in zip(group, calls, results, strict=True):
            out, p.s0 = call.owner.complete(call, feats, k, v)
            p.whisper = out[None]


def _whisper_batch(session: Any, calls: list[WhisperCall]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """One call of whisper_stream_batch.onnx for steps of one shape; their kept frames padded to the longest."""
    B = len(calls)
    lens = np.array([c.past_k.shape[0] for c in calls], np.int64)
    P = int(lens.max())
    tail = calls[0].past_k.shape[1:]
    past_k = np.zeros((B, P) + tail, np.float32)
    past_v = np.zeros_like(past_k)
    for b, c in enumerate(calls):
        past_k[b, : lens[b]], past_v[b, : lens[b]] = c.past_k, c.past_v
    feats, k, v = session.run(
        None,
        {
            "mel": np.stack([c.mel for c in calls]),
            "take": calls[0].take,
            "positions": np.stack([c.positions for c in calls]),
            "past_k": past_k,
            "past_v": past_v,
            "past_len": lens,
        },
    )
    return [(feats[b], k[b], v[b]) for b in range(B)]


def _adapter(plans: list[BlockPlan], batch: bool, stats: BatchStats) -> None:
    for p in plans:
        p.stream.adapter_input(p)
    joinable = [p for p in plans if batch and p.f0 - p.c0 >= ADAPTER_CONTEXT and p.c1 - p.f1 >= ADAPTER_CONTEXT]
    alone = [p for p in plans if p not in joinable]
    for p in alone:
        stats.adapter.append(1)
        p.feats, p.probs = p.stream.animator.audio_features(p.whisper, p.rel)
    if not joinable:
        return
    stats.adapter.append(len(joinable))
    an = joinable[0].stream.animator
    offsets = np.cumsum(np.array([0] + [p.whisper.shape[1] for p in joinable], np.int64))
    source = np.concatenate([p.whisper for p in joinable], axis=1)
    # each block's positions in the concatenated frames; its last frame's interpolation weight on the next
    # block's first frame is 0
    shifted = [p.rel + np.float32(o) for p, o in zip(joinable, offsets[:-1], strict=True)]
    positions = np.concatenate(shifted).astype(np.float32)
    feats, probs = an.audio_features(source, positions)
    at = 0
    for p in joinable:
        n = p.rel.shape[0]
        p.feats = feats[at : at + n]
        p.probs = probs[at : at + n] if probs is not None else None
        at += n


def _motion(plans: list[BlockPlan], batch: bool, stats: BatchStats) -> None:
    groups: dict[int, list[BlockPlan]] = defaultdict(list)
    for p in plans:
        groups[id(p.stream.motion) if batch else id(p)].append(p)
    for group in groups.values():
        stats.motion.append(len(group))
        an, motion = group[0].stream.animator, group[0].stream.motion
        coef, verts = an.run_motion(motion, np.concatenate([p.visemes for p in group]))
        at = 0
        for p in group:
            n = p.visemes.shape[0]
            p.coef, p.verts = coef[at : at + n], verts[at : at + n]
            at += n
