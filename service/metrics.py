"""Prometheus metrics, one registry per app (no process-global collectors)."""

from __future__ import annotations

import time

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import GaugeMetricFamily
from starlette.types import ASGIApp, Message, Receive, Scope, Send


class _JobGauge:
    def __init__(self, store):
        self.store = store

    def describe(self):
        return []

    def collect(self):
        g = GaugeMetricFamily("imitator_jobs", "Enrolment jobs by status", labels=["status"])
        try:
            for status, n in self.store.job_counts().items():
                g.add_metric([status], n)
        except Exception:
            pass
        yield g


class Metrics:
    def __init__(self, store):
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter("imitator_http_requests", "HTTP requests", ["method", "route", "status"], registry=r)
        self.latency = Histogram(
            "imitator_http_request_duration_seconds",
            "HTTP request latency",
            ["method", "route"],
            registry=r,
            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60),
        )
        self.animations = Counter("imitator_animations", "Animations generated", ["format", "style"], registry=r)
        self.animation_seconds = Histogram(
            "imitator_animation_inference_seconds",
            "Inference time per animation",
            registry=r,
            buckets=(0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 30, 60),
        )
        self.audio_seconds = Counter("imitator_animated_audio_seconds", "Seconds of audio animated", registry=r)
        self.jobs_finished = Counter("imitator_jobs_finished", "Enrolment jobs finished", ["status"], registry=r)
        self.jobs_submitted = Counter("imitator_jobs_submitted", "Enrolment jobs submitted", registry=r)
        self.streams_active = Gauge("imitator_streams_active", "Live streams (/v1/stream) running", registry=r)
        self.stream_frames = Counter("imitator_stream_frames", "Frames sent on live streams", registry=r)
        self.stream_late_frames = Counter(
            "imitator_stream_late_frames",
            "Stream frames sent more than 100 ms after the audio that made them final",
            registry=r,
        )
        self.model_loaded = Gauge("imitator_model_loaded", "1 when the exported model is loaded", registry=r)
        r.register(_JobGauge(store))


class MetricsMiddleware:
    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            label = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(scope["method"], label, str(status["code"])).inc()
            self.metrics.latency.labels(scope["method"], label).observe(time.perf_counter() - start)
