"""The frozen Whisper encoder, run incrementally for one stream (whisper_stream.onnx, a step of
model.whisper.WhisperEncoder.forward_cached).

Offline, every encoder frame attends to the whole clip. A stream cannot wait for the whole clip, and
re-running the encoder on a sliding window (the other mode of runtime/streaming.py) recomputes the same
left context for every block and still cuts the attention off one window back. Here each step computes
only the frames that are new or still provisional and lets them attend to the keys and values *kept*
from earlier steps, at every layer, as a decoder's KV cache does:

* frames up to the block's end are *committed*: their keys/values (and outputs, for the adapter's
  convolution context) are kept and never recomputed. They were computed hearing the block and its
  lookahead, not the rest of the clip; that is the approximation (offline they hear everything);
* frames in the lookahead are computed, used, and recomputed by the next step, when more audio is there;
* the convolutions are exact on the left (the step gets the mel frames before the new ones) and, as in
  the sliding window, zero-padded past the last frame wanted. Frames keep their offline positional rows,
  so attention up to `max_cache` frames back is what the offline encoder sees but for the staleness above.

Whisper's positional table has 1500 rows (30 s). When a stream reaches it, the encoder *rebases*: the
cache is dropped and the last `rebase_keep` frames are recomputed from row 0 (one longer step, about
every 25 s of audio), which is why the stream keeps their mel frames.

Cost per second of audio: about the frames of a second plus the lookahead's recomputation, against the
sliding window's whole window per block (measured in docs/streaming.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

# room past `max_cache` before the kept frames are moved to the front (a copy every SLACK committed frames)
SLACK = 64


@dataclass
class WhisperCall:
    """One stream's step input: the mel frames (80,M), which convolution outputs are the new frames (n,),
    their positional rows (n,), and the kept keys/values (P,L,h,dh) they attend to (views, not copies)."""

    owner: StreamingWhisper
    mel: np.ndarray
    take: np.ndarray
    positions: np.ndarray
    past_k: np.ndarray
    past_v: np.ndarray
    start: int
    s_commit: int
    rebase: bool

    def feeds(self) -> dict[str, np.ndarray]:
        """The inputs of whisper_stream.onnx (one stream)."""
        return {
            "mel": self.mel[None],
            "take": self.take,
            "positions": self.positions,
            "past_k": self.past_k,
            "past_v": self.past_v,
        }

    def shape_key(self) -> tuple[int, int, int]:
        """Blocks with equal keys run in one call of whisper_stream_batch.onnx (their kept frames may differ
        in number: padded and masked)."""
        return (int(self.mel.shape[1]), int(self.take[0]) if self.take.size else 0, int(self.take.size))


class StreamingWhisper:
    """One stream's encoder state. `step` returns the encoder outputs for source frames [first, s_end)."""

    def __init__(
        self,
        session: Any,  # an onnxruntime.InferenceSession of whisper_stream.onnx (onnxruntime ships no types)
        n_ctx: int = 1500,
        max_cache: int = 500,
        rebase_keep: int = 250,
        context: int = 16,
    ) -> None:
        if not 0 < rebase_keep < n_ctx - 200 or max_cache < rebase_keep:
            raise ValueError("need 0 < rebase_keep < n_ctx - 200 and max_cache >= rebase_keep")
        _, layers, heads, head_dim = session.get_inputs()[3].shape  # past_k: (P, L, h, dh)
        d = heads * head_dim
        self.session, self.n_ctx = session, int(n_ctx)
        self.max_cache, self.rebase_keep, self.context = int(max_cache), int(rebase_keep), int(context)
        # frames first, so the kept frames buf[lo:hi] are one contiguous input; grown as a stream lengthens
        self._k = np.zeros((64, layers, heads, head_dim), np.float32)
        self._v = np.zeros_like(self._k)
        self._lo = self._hi = 0
        self._out = np.zeros((0, d), np.float32)  # outputs of committed frames [_out_off, committed)
        self._out_off = 0
        self.committed = 0  # source frames [0, committed) are final
        self.shift = 0  # a frame's positional row is its index - shift

    def mel_needed_from(self) -> int:
        """The first mel frame a later step may read (its convolution context, or a rebase)."""
        return max(0, 2 * (self.committed - self.rebase_keep) - 4)

    def mel_span(self, s_end: int) -> tuple[int, int]:
        """The mel frames [a, b) that `step(..., s_end, ...)` reads: the new frames' convolution context on
        the left; on the right, exactly the frames of [.., s_end) (never what else has arrived, so the
        result does not depend on how the audio was chunked; b may pass the frames there are at the clip's
        end, where offline pads too)."""
        start = self._start(s_end)
        return max(0, 2 * start - 4), 2 * s_end

    def _start(self, s_end: int) -> int:
        """The first frame a step computes: the first not committed, or, past the positional table, the
        first of the frames a rebase recomputes."""
        if s_end - self.shift > self.n_ctx:
            return max(0, self.committed - self.rebase_keep)
        return self.committed

    def step(self, mel: np.ndarray, s_end: int, s_commit: int) -> tuple[np.ndarray, int]:
        """mel: the normalised mel frames of `mel_span(s_end)` (fewer at the clip's end); s_end: one past
        the last source frame wanted; s_commit: frames before it become final.
        -> (outputs (n, d) of source frames [first, s_end), first). One stream's step alone: `request`,
        the graph, then `complete` (runtime/stream_batch.py runs many streams' requests in one call)."""
        call = self.request(mel, s_end, s_commit)
        feats, k, v = self.session.run(None, call.feeds())
        return self.complete(call, feats[0], k, v)

    def request(self, mel: np.ndarray, s_end: int, s_commit: int) -> WhisperCall:
        """The step's input (arguments as `step`'s); nothing changes until `complete`."""
        s_commit = max(self.committed, min(s_commit, s_end))
        start = self._start(s_end)
        rebase = start < self.committed
        shift = start if rebase else self.shift
        m_a = max(0, 2 * start - 4)  # even, so conv output i is source frame m_a/2 + i
        past = slice(0, 0) if rebase else slice(self._lo, self._hi)
        return WhisperCall(
            self,
            np.ascontiguousarray(mel, np.float32),
            np.arange(start - m_a // 2, s_end - m_a // 2, dtype=np.int64),
            np.arange(start, s_end, dtype=np.int64) - shift,
            self._k[past],
            self._v[past],
            start,
            s_commit,
            rebase,
        )

    def complete(self, call: WhisperCall, feats: np.ndarray, k: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, int]:
        """Take the step's outputs for `call`: feats (n,d), keys/values (n,L,h,dh) of its new frames.
        -> as `step`."""
        start, s_commit = call.start, call.s_commit
        if call.rebase:  # a rebase: recompute from positional row 0
            self.shift, self._lo, self._hi = start, 0, 0
        n = s_commit - start
        self._keep(k[:n], v[:n])
        # outputs: committed ones before `start` stay as they were (a rebase recomputes and replaces them)
        kept = self._out[: max(0, start - self._out_off)]
        out_from = self._out_off if kept.shape[0] else start
        self._out = np.concatenate([kept, feats[:n]])
        self._out_off = out_from
        self.committed = s_commit
        first = max(self._out_off, start - self.context)
        result = np.concatenate([self._out[first - self._out_off : start - self._out_off], feats])
        cut = max(0, self.committed - self.context - self._out_off)  # the next step's context only
        self._out, self._out_off = self._out[cut:], self._out_off + cut
        return result, first

    def _keep(self, k: np.ndarray, v: np.ndarray) -> None:
        n = k.shape[0]
        if self._hi + n > self._k.shape[0]:
            m = self._hi - self._lo
            cap = self._k.shape[0]
            if m + n > cap // 2 and cap < self.max_cache + SLACK:  # grow (doubling), up to a bound
                cap = min(2 * cap + n, self.max_cache + SLACK)
            cap = max(cap, m + n)
            if cap > self._k.shape[0]:
                k_buf = np.zeros((cap,) + self._k.shape[1:], np.float32)
                v_buf = np.zeros_like(k_buf)
            else:  # full size already: move the kept frames in place
                k_buf, v_buf = self._k, self._v
            k_buf[:m], v_buf[:m] = (
                self._k[self._lo : self._hi],
                self._v[self._lo : self._hi],
            )  # the kept frames to the front
            self._k, self._v, self._lo, self._hi = k_buf, v_buf, 0, m
        self._k[self._hi : self._hi + n], self._v[self._hi : self._hi + n] = k, v
        self._hi += n
        self._lo = max(self._lo, self._hi - self.max_cache)

    @property
    def state_bytes(self) -> int:
        """Bytes this stream holds (the preallocated cache, mostly)."""
        return int(self._k.nbytes + self._v.nbytes + self._out.nbytes)
