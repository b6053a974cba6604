"""Streams in fleet mode (issue 32), on the real parts: two API replicas (`python -m imitator serve`) on one
PostgreSQL database, one RabbitMQ queue and one data directory (harness/fleet.py). Either replica serves a
stream with the fleet's key; a replica stopped mid-stream (SIGTERM, as an orchestrator stops it) closes its
streams with 1012 (service restart), and examples/stream_wav.py --reconnect resumes on the other replica with
a new stream, its frames numbered on from where the first stopped."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from benchmarks.real_speech import load_speech_dir
from harness.fleet import KEY, PG_ADMIN, Fleet, amqp_queue, wait_broker
from harness.fleet import pg_database as fresh_database
from imitator.constants import num_frames_for

ROOT = Path(__file__).resolve().parent.parent


def stream_wav_module():
    spec = importlib.util.spec_from_file_location("stream_wav", ROOT / "examples" / "stream_wav.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def ws(proc) -> str:
    return f"ws://127.0.0.1:{proc.port}/v1/stream"


def short_stream(proc, audio) -> list[dict]:
    with connect(ws(proc), additional_headers={"Authorization": f"Bearer {KEY}"}, max_size=None) as c:
        c.send(json.dumps({"type": "start", "outputs": ["basis"], "lookahead_ms": 300}))
        assert json.loads(c.recv())["type"] == "header"
        c.send((np.clip(audio, -1, 1) * 32767).astype("<i2").tobytes())
        c.send(json.dumps({"type": "end"}))
        return [json.loads(m) for m in c]


@pytest.mark.slow
def test_streams_on_any_replica_and_a_stopped_replica_hands_over(tmp_path):
    try:
        wait_broker(timeout_s=10)
    except Exception as e:
        pytest.fail(f"RabbitMQ is not reachable on 127.0.0.1:5672: {e}", pytrace=False)
    clips = load_speech_dir(ROOT / "tests" / "data" / "real_speech_dev")
    speech = np.concatenate([c.audio for c in clips[:3]])[: 8 * 16000]
    with fresh_database(PG_ADMIN) as db, amqp_queue() as q:
        fleet = Fleet(tmp_path, db, q)
        try:
            a, b = fleet.start_api(), fleet.start_api()
            # any replica serves a stream, with the same key
            for proc in (a, b):
                msgs = short_stream(proc, speech[:16000])
                assert msgs[-1]["type"] == "end" and msgs[-1]["frames"] == num_frames_for(16000)

            mod = stream_wav_module()
            result: dict = {}

            def client():
                result.update(
                    asyncio.run(
                        mod.stream_file(ws(a), KEY, speech, chunk_ms=100, speed=1.0, quiet=True, reconnect=[ws(b)])
                    )
                )

            t = threading.Thread(target=client)
            t.start()
            time.sleep(3.0)  # mid-stream: about 3 s of the 8 s sent
            a.popen.send_signal(signal.SIGTERM)  # an orchestrator's stop: uvicorn's graceful shutdown
            a.popen.wait(timeout=60)
            t.join(60)
            assert not t.is_alive(), "the client hung after the replica stopped"
        except BaseException:
            print(fleet.logs())
            raise
        finally:
            fleet.stop()
    seams = result["seams"]
    assert len(seams) == 1 and seams[0]["close_code"] == 1012, seams  # the clean close of a shutting-down server
    assert seams[0]["next_url"] == ws(b) and 30 <= seams[0]["frame"] < 240, seams
    # the second stream went on from the first frame not received: every frame once, in order, up to the end
    t_all = np.concatenate([m["t"] for m in result["frames"]])
    T = num_frames_for(speech.size)
    assert abs(t_all.size - T) <= 1, (t_all.size, T)
    np.testing.assert_allclose(t_all, np.arange(t_all.size) / 30, atol=1e-3)
    assert result["end"]["frames"] == t_all.size
