"""integrations/pipecat: ImitatorAnimator in a real Pipecat 1.14 pipeline (queued TTS audio at 24 kHz ->
the processor -> a sink), against the real server: the animation frames arrive in order, with bounded
latency, and the audio passes through."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pipecat")
from pipecat.frames.frames import (
    EndFrame,
    Frame,
    OutputTransportMessageFrame,
    TTSAudioRawFrame,  # noqa: E402
    TTSStartedFrame,
    TTSStoppedFrame,
)
from pipecat.pipeline.pipeline import Pipeline  # noqa: E402
from pipecat.pipeline.worker import PipelineWorker  # noqa: E402
from pipecat.processors.frame_processor import FrameProcessor  # noqa: E402
from pipecat.workers.runner import WorkerRunner  # noqa: E402
from scipy.signal import resample_poly  # noqa: E402

from benchmarks.real_speech import load_speech_dir  # noqa: E402
from imitator.constants import num_frames_for  # noqa: E402
from integrations.pipecat import ImitatorAnimationFrame, ImitatorAnimator  # noqa: E402
from support.service import KEY_A, running_server, settings_for  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"
TTS_RATE = 24000  # a typical TTS service's rate; the processor resamples to 16 kHz


class Sink(FrameProcessor):
    """The pipeline's end: what reached it, and when."""

    def __init__(self):
        super().__init__()
        self.got: list[tuple[float, Frame]] = []

    async def process_frame(self, frame, direction):
        await super().process_frame(frame, direction)
        self.got.append((time.perf_counter(), frame))
        await self.push_frame(frame, direction)


@pytest.mark.slow
def test_tts_audio_becomes_animation_frames_in_a_pipeline(tmp_path):
    clips = load_speech_dir(ROOT / "tests" / "data" / "real_speech_dev")
    utterances = [clips[3].audio[: int(2.5 * 16000)], clips[5].audio[: int(1.5 * 16000)]]
    with running_server(settings_for(tmp_path, EXPORT)) as url:
        animator = ImitatorAnimator(url, KEY_A, as_messages=True)
        sink = Sink()
        task = PipelineWorker(Pipeline([animator, sink]))
        pushed: list[tuple[int, float, float]] = []  # (utterance, seconds of its audio, when pushed)

        async def feed():
            for u, speech in enumerate(utterances, start=1):
                await task.queue_frame(TTSStartedFrame())
                pcm = (np.clip(resample_poly(speech, 3, 2), -1, 1) * 32767).astype("<i2").tobytes()
                step = 2 * TTS_RATE // 50  # 20 ms frames, at real-time pace
                t0 = time.perf_counter()
                for i in range(0, len(pcm), step):
                    await asyncio.sleep(max(0.0, t0 + i / 2 / TTS_RATE - time.perf_counter()))
                    await task.queue_frame(TTSAudioRawFrame(pcm[i : i + step], TTS_RATE, 1))
                    pushed.append((u, (i + step) / 2 / TTS_RATE, time.perf_counter()))
                await task.queue_frame(TTSStoppedFrame())
            await task.queue_frame(EndFrame())

        async def main():
            feeder = asyncio.create_task(feed())
            runner = WorkerRunner(handle_sigint=False)
            await runner.add_workers(task)
            await runner.run()
            await feeder

        asyncio.run(asyncio.wait_for(main(), 120))

    assert not animator.errors, animator.errors
    anim = [(t, f) for t, f in sink.got if isinstance(f, ImitatorAnimationFrame)]
    audio = [f for _, f in sink.got if isinstance(f, TTSAudioRawFrame)]
    messages = [f for _, f in sink.got if isinstance(f, OutputTransportMessageFrame)]
    assert len(audio) == sum(int(np.ceil(len(s) * 1.5 / (TTS_RATE // 50))) for s in utterances)  # passed on
    for u, speech in enumerate(utterances, start=1):
        frames = [(t, f) for t, f in anim if f.utterance == u]
        T = num_frames_for(speech.size)
        # in order, none missing; the stream resampler may hold back a few ms of the tail (at most a frame)
        assert [f.index for _, f in frames] == list(range(len(frames))) and abs(len(frames) - T) <= 1
        assert len(frames[0][1].values["arkit"]) == 52 and len(frames[0][1].names["arkit"]) == 52
        jaw = np.array([f.values["arkit"][f.names["arkit"].index("jawOpen")] for _, f in frames])
        assert jaw.max() > 0.05
        # latency: from when the source had pushed the audio up to a frame's time to the frame at the sink
        sent = [(s, w) for uu, s, w in pushed if uu == u]
        lat = []
        for arrived, f in frames[:-10]:  # the tail is flushed at the stream's end
            when = next(w for s, w in sent if s >= f.t)
            lat.append(arrived - when)
        lat = np.asarray(lat)
        assert np.percentile(lat, 50) < 0.3 + 0.1 + 0.2 and lat.max() < 1.0, np.percentile(lat, [50, 99])
    assert len(messages) == len(anim) and messages[0].message["type"] == "imitator-frame"
    end_at = (
        next(i for i, (_, f) in enumerate(sink.got) if isinstance(f, EndFrame))
        if any(isinstance(f, EndFrame) for _, f in sink.got)
        else len(sink.got)
    )
    assert all(i < end_at for i, (_, f) in enumerate(sink.got) if isinstance(f, ImitatorAnimationFrame))
