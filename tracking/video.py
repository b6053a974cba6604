"""Talking-head video -> reference clip in the model topology.

``probe(data)`` is cheap (container + stream headers only; for the API process).
``track_video(data)`` (enrolment worker) does the work:

1. decode with PyAV in one pass: video frames (downscaled to <= 720 px) and audio (16 kHz mono float32);
2. mediapipe FaceMesh(refine_landmarks=True, max_num_faces=1) in tracking mode on every frame
   (offline; legacy ``mediapipe.solutions``), image -> our axes (+x subject's left, +y up, +z to camera);
   its face detector counts the faces on every 10th frame (another person in the picture is an error);
3. head pose removed per frame by a similarity (Umeyama) fit of the rigid vertices onto the (metric)
   model template, the pose smoothed over time (it changes slowly; the per-frame fit jitters); the
   inter-pupillary-distance scale (63 mm) is measured and optional (``ipd_scale``);
4. frames without a face are interpolated (more than 20 % lost is an error);
5. resampled to 30 fps from the frame timestamps, audio cut to the video's time line (a source above
   ~40 fps is tracked on every second frame: MIN_TRACKED_INTERVAL_S);
6. the person's neutral template: per-vertex median of the frames with the smallest inner-lip gap.

Errors are ``VideoError`` with a stable ``code`` (= the service's problem slug) and a user message.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from imitator.constants import FPS, SAMPLE_RATE
from imitator.face import mediapipe_mesh as mm

INTERPUPILLARY_M = 0.063
MAX_LOST_SHARE = 0.20
MAX_MULTI_FACE_SHARE = 0.10
MAX_SIDE = 720
NEUTRAL_SHARE = 0.15
POSE_SIGMA = 0.0  # frames (source rate) of temporal smoothing of the head-pose fit (measured: no gain on the fixture)
# Frames closer than this to the last tracked one are decoded but not tracked: the clip is resampled to 30 fps,
# so a 60 fps phone video would cost twice the face tracking (most of an enrolment's time) for nothing.
# 0.75 / FPS keeps every frame of a 30 fps video with timestamp jitter (browser recordings) and every
# second one at 50-60 fps (25-30 fps tracked).
MIN_TRACKED_INTERVAL_S = 0.75 / FPS
# Another face in the picture is looked for by a face detector on every FACE_COUNT_EVERY-th tracked frame, not
# by the face mesh: FaceMesh(max_num_faces=2) runs its face detector on every frame while it tracks only one
# face (it keeps looking for the second). Measured on a 17.3 s 512 px clip: 7.5-8.2 -> 4.9-5.3 ms a frame with
# max_num_faces=1, the same landmarks (0.0 px apart), for a detector call of 3 ms every 10 frames.
FACE_COUNT_EVERY = 10
VIDEO_FORMATS = {"mp4", "mov", "webm", "mkv"}
# ffmpeg demuxer names for those containers
_ACCEPTED_DEMUXERS = ("mov", "mp4", "matroska", "webm")

Progress = Callable[[str, float], None]


class VideoError(Exception):
    """A problem with the user's video; ``code`` is the service problem slug, str(e) the message."""

    def __init__(self, code: str, message: str, title: str = "Unusable video"):
        super().__init__(message)
        self.code = code
        self.title = title


@dataclass
class VideoInfo:
    container: str
    duration_s: float
    width: int
    height: int
    fps: float
    video_codec: str
    audio_codec: str


@dataclass
class TrackedClip:
    vertices: np.ndarray  # (T,468,3) float32 m, 30 fps, pose removed
    audio: np.ndarray  # (S,) float32 16 kHz, S ~ T/30*16000
    template: np.ndarray  # (468,3) float32 neutral face estimate
    info: dict = field(default_factory=dict)
    # mediapipe's own per-frame tracks at the same 30 fps (the lift's `vertices` are refit to the model's basis and
    # lose the eyelids): "landmarks" (T,468,3) float32 pose removed, metric; "poses" (T,3,4) float32 [sR | t]
    # taking each frame's model-axis landmarks onto the template (pose_matrix: 3-D, mediapipe's depth); "head_poses"
    # the pose the non-verbal style reads: with a basis the lift's (fitted to the flow-tracked upper face), else
    # tracking.lift.fit_poses_2d on mediapipe's upper-face landmarks ("head_pose_method" says which).
    raw: dict = field(default_factory=dict)


def looks_like_video(data: bytes) -> bool:
    """ISO-BMFF (mp4/mov: 'ftyp' box) or Matroska/WebM (EBML magic)."""
    head = data[:64]
    return head[4:8] in (b"ftyp", b"moov", b"mdat", b"free", b"wide", b"skip") or head[:4] == b"\x1a\x45\xdf\xa3"


def _open(data):
    import av

    src = io.BytesIO(data) if isinstance(data, (bytes, bytearray, memoryview)) else str(data)
    try:
        c = av.open(src, mode="r", metadata_errors="ignore")
    except Exception as e:
        raise VideoError(
            "invalid-video",
            f"the video could not be opened ({type(e).__name__}); send an mp4, mov, webm or mkv file",
            "Unreadable video",
        ) from e
    fmt = c.format.name or ""
    if not any(d in fmt.split(",") for d in _ACCEPTED_DEMUXERS):
        c.close()
        raise VideoError(
            "invalid-video", f"unsupported container '{fmt}'; send an mp4, mov, webm or mkv file", "Unreadable video"
        )
    return c


def _duration(c, stream) -> float:
    if stream.duration is not None and stream.time_base is not None:
        return float(stream.duration * stream.time_base)
    if c.duration is not None:
        return float(c.duration) / 1e6
    return float("nan")


def probe(data, min_seconds: float = 3.0, max_seconds: float = 300.0) -> VideoInfo:
    """Headers only: the container opens, it has a video and an audio stream, the duration is sane."""
    c = _open(data)
    with c:
        if not c.streams.video:
            raise VideoError("invalid-video", "the file has no video stream", "No video")
        if not c.streams.audio:
            raise VideoError(
                "no-audio-track",
                "the video has no audio track; record the clip with sound "
                "(the speech is needed to learn how you articulate)",
                "No audio track",
            )
        v, a = c.streams.video[0], c.streams.audio[0]
        dur = _duration(c, v)
        if not np.isfinite(dur):  # live-recorded webm often has no duration in the header
            dur = _duration(c, a)
        if np.isfinite(dur):
            if dur < min_seconds:
                raise VideoError(
                    "clip-too-short",
                    f"the video is {dur:.2f} s long; at least {min_seconds:g} s of speech is needed",
                    "Clip too short",
                )
            if dur > max_seconds + 1.0:
                raise VideoError(
                    "clip-too-long", f"the video is {dur:.1f} s long; the limit is {max_seconds:g} s", "Clip too long"
                )
        rate = float(v.average_rate) if v.average_rate else float("nan")
        return VideoInfo(
            container=c.format.name,
            duration_s=dur,
            width=int(v.codec_context.width or 0),
            height=int(v.codec_context.height or 0),
            fps=rate,
            video_codec=v.codec_context.name,
            audio_codec=a.codec_context.name,
        )


# ---------------------------------------------------------------- geometry
def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum ||s R src_i + t - dst_i||^2 (Umeyama 1991). src, dst: (N,3)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s)
    t = mu_d - s * R @ mu_s
    return s, R, t


def image_to_model_axes(lm: np.ndarray) -> np.ndarray:
    """mediapipe pixel landmarks (x right, y down, z away from camera, x units) -> +x image right
    (= subject's left in a frontal view), +y up, +z towards the camera."""
    return np.stack([lm[..., 0], -lm[..., 1], -lm[..., 2]], axis=-1)


def pose_matrix(points: np.ndarray, template: np.ndarray, rigid=mm.RIGID_VERTICES) -> np.ndarray:
    """(3,4) similarity [sR | t] taking model-axis points' rigid vertices onto the template's."""
    rigid = np.asarray(rigid)
    s, R, t = umeyama(points[rigid].astype(np.float64), template[rigid].astype(np.float64))
    return np.concatenate([s * R, t[:, None]], axis=1)


def normalise_pose(points: np.ndarray, template: np.ndarray, rigid=mm.RIGID_VERTICES) -> np.ndarray:
    """(478 or 468,3) model-axis points -> the same, similarity-aligned onto template's rigid vertices."""
    A = pose_matrix(points, template, rigid)
    return points @ A[:, :3].T + A[:, 3]


def resample_times(values: np.ndarray, times: np.ndarray, out_times: np.ndarray) -> np.ndarray:
    """Linear interpolation of (N,...) samples at increasing times -> (M,...) at out_times (clamped)."""
    flat = values.reshape(len(values), -1)
    idx = np.searchsorted(times, out_times, side="right") - 1
    idx = np.clip(idx, 0, len(times) - 2) if len(times) > 1 else np.zeros_like(idx)
    if len(times) == 1:
        return np.repeat(flat[:1], len(out_times), 0).reshape((len(out_times),) + values.shape[1:])
    t0, t1 = times[idx], times[idx + 1]
    w = np.clip((out_times - t0) / np.maximum(t1 - t0, 1e-9), 0.0, 1.0)[:, None]
    out = flat[idx] * (1 - w) + flat[idx + 1] * w
    return out.reshape((len(out_times),) + values.shape[1:])


def neutral_template(vertices: np.ndarray, share: float = NEUTRAL_SHARE) -> np.ndarray:
    """Per-vertex median of the frames whose inner-lip gap is in the smallest ``share``."""
    gap = np.linalg.norm(vertices[:, mm.INNER_LIP_PAIR[0]] - vertices[:, mm.INNER_LIP_PAIR[1]], axis=-1)
    k = max(1, int(round(share * len(gap))))
    sel = np.argsort(gap, kind="stable")[:k]
    return np.median(vertices[sel], axis=0).astype(np.float32)


# ---------------------------------------------------------------- tracking
class _Graph:
    """A mediapipe solution (a graph with its own threads), closed on exit."""

    def __init__(self, graph):
        self._graph = graph

    def close(self):
        self._graph.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class FaceTracker(_Graph):
    """mediapipe FaceMesh in tracking mode; ``process(rgb)`` -> list of (478,3) pixel landmark arrays."""

    def __init__(self, static: bool = False, max_faces: int = 1):
        import mediapipe as mp  # heavy: imported only where tracking runs (the enrolment worker)

        super().__init__(
            mp.solutions.face_mesh.FaceMesh(
                static_image_mode=static,
                refine_landmarks=True,
                max_num_faces=max_faces,
                min_detection_confidence=0.5,
                min_tracking_confidence=0.5,
            )
        )

    def process(self, rgb: np.ndarray) -> list[np.ndarray]:
        h, w = rgb.shape[:2]
        res = self._graph.process(np.ascontiguousarray(rgb))
        out = []
        for f in res.multi_face_landmarks or []:
            out.append(np.array([[p.x * w, p.y * h, p.z * w] for p in f.landmark], dtype=np.float64))
        return out


class FaceCounter(_Graph):
    """mediapipe's short-range face detector (the one FaceMesh uses to find faces): ``count(rgb)`` -> faces seen."""

    def __init__(self, min_confidence: float = 0.5):
        import mediapipe as mp

        super().__init__(
            mp.solutions.face_detection.FaceDetection(model_selection=0, min_detection_confidence=min_confidence)
        )

    def count(self, rgb: np.ndarray) -> int:
        return len(self._graph.process(np.ascontiguousarray(rgb)).detections or [])


def _scaled_size(w: int, h: int, max_side: int) -> tuple[int, int]:
    s = min(1.0, max_side / max(w, h))
    return max(2, int(round(w * s / 2)) * 2), max(2, int(round(h * s / 2)) * 2)


def decode_and_track(
    data,
    progress: Progress | None = None,
    max_side: int = MAX_SIDE,
    max_seconds: float = 300.0,
    expected_duration: float = float("nan"),
    flow=None,
    min_interval_s: float = MIN_TRACKED_INTERVAL_S,
):
    """One pass over the file: (times (N,), landmarks list (None where no face), faces counted on every
    FACE_COUNT_EVERY-th tracked frame, audio 16 kHz (from the video's first frame), stats). ``flow`` (a
    tracking.lift.FlowTracker) is fed every tracked frame's grey image and landmarks, so optical flow needs no
    second decoding pass. Frames less than ``min_interval_s`` after the last tracked one are skipped
    (``stats["skipped_frames"]``)."""
    import av
    from av.audio.resampler import AudioResampler

    c = _open(data)
    stats = {"track_ms": 0.0, "decode_ms": 0.0, "skipped_frames": 0}
    times, lms, face_counts, audio_chunks = [], [], [], []
    audio_t0 = None
    with c, FaceTracker() as tracker, FaceCounter() as counter:
        if not c.streams.video:
            raise VideoError("invalid-video", "the file has no video stream", "No video")
        if not c.streams.audio:
            raise VideoError(
                "no-audio-track", "the video has no audio track; record the clip with sound", "No audio track"
            )
        vs, as_ = c.streams.video[0], c.streams.audio[0]
        vs.thread_type = "AUTO"
        resampler = AudioResampler(format="flt", layout="mono", rate=SAMPLE_RATE)
        size = None
        t_dec = time.perf_counter()
        last_report = 0.0
        try:
            for packet in c.demux(vs, as_):
                for frame in packet.decode():
                    if packet.stream.type == "audio":
                        if audio_t0 is None and frame.time is not None:
                            audio_t0 = float(frame.time)
                        for rf in resampler.resample(frame):
                            audio_chunks.append(rf.to_ndarray().reshape(-1))
                        continue
                    t = frame.time if frame.time is not None else len(times) / float(vs.average_rate or FPS)
                    if times and t <= times[-1]:
                        continue  # duplicate / out-of-order timestamp
                    if times and t - times[-1] < min_interval_s:
                        stats["skipped_frames"] += 1
                        continue
                    if t - (times[0] if times else t) > max_seconds + 1.0:
                        raise VideoError(
                            "clip-too-long", f"the video is longer than {max_seconds:g} s", "Clip too long"
                        )
                    if size is None:
                        size = _scaled_size(frame.width, frame.height, max_side)
                    rgb = frame.to_ndarray(format="rgb24", width=size[0], height=size[1])
                    t1 = time.perf_counter()
                    faces = tracker.process(rgb)
                    if len(times) % FACE_COUNT_EVERY == 0:
                        face_counts.append(counter.count(rgb))
                    stats["track_ms"] += 1000 * (time.perf_counter() - t1)
                    times.append(float(t))
                    lms.append(faces[0] if faces else None)  # FaceTracker(max_faces=1): one at most
                    if flow is not None:
                        t2 = time.perf_counter()
                        flow.push(len(times) - 1, _grey(rgb), lms[-1])
                        stats["flow_ms"] = stats.get("flow_ms", 0.0) + 1000 * (time.perf_counter() - t2)
                    if progress is not None:
                        # browser recordings often have no duration in the header: assume ~30 s
                        expect = expected_duration if np.isfinite(expected_duration) and expected_duration > 0 else 30.0
                        frac = min(0.95, (t - times[0]) / expect)
                        if frac - last_report > 0.05:
                            last_report = frac
                            progress("tracking", frac)
            for rf in resampler.resample(None):
                audio_chunks.append(rf.to_ndarray().reshape(-1))
        except VideoError:
            raise
        except av.error.FFmpegError as e:
            if not times:
                raise VideoError("invalid-video", f"the video could not be decoded ({e})", "Unreadable video") from e
            # a truncated tail (e.g. an interrupted browser recording): keep what decoded
            stats["truncated"] = str(e)
        if flow is not None:
            t2 = time.perf_counter()
            flow.finish()
            stats["flow_ms"] = stats.get("flow_ms", 0.0) + 1000 * (time.perf_counter() - t2)
        # flow_ms: what the loop waited for the flow (all of its time when inline; with the flow in its own
        # thread, only the waits for its backlog and its end)
        stats["decode_ms"] = 1000 * (time.perf_counter() - t_dec) - stats["track_ms"] - stats.get("flow_ms", 0.0)
        stats["size"] = size
    audio = np.concatenate(audio_chunks).astype(np.float32) if audio_chunks else np.zeros(0, np.float32)
    if times and audio_t0 is not None:  # put the audio on the video's time line
        shift = int(round((times[0] - audio_t0) * SAMPLE_RATE))
        audio = audio[shift:] if shift >= 0 else np.concatenate([np.zeros(-shift, np.float32), audio])
    return np.asarray(times), lms, np.asarray(face_counts, dtype=int), audio, stats


def _grey(rgb: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def track_video(
    data,
    template: np.ndarray | None = None,
    progress: Progress | None = None,
    min_seconds: float = 3.0,
    max_seconds: float = 300.0,
    smooth_sigma: float = 0.0,
    pose_sigma: float = POSE_SIGMA,
    ipd_scale: bool = False,
    max_side: int = MAX_SIDE,
    basis=None,
    lift_config=None,
    lift_inputs: dict | None = None,
) -> TrackedClip:
    """Video bytes (or a path) -> TrackedClip in the model topology; raises VideoError.

    With an expression ``basis`` (tracking.lift.ExpressionBasis, shipped with the model) the 3-D motion
    is the model-based lift (2-D pose, optical flow, expression fit: tracking/lift.py); without one it
    is mediapipe's own 3-D landmarks after pose removal (``info["geometry"]`` says which). ``lift_inputs``: a dict
    that, with a basis, is filled with the lift's inputs (diagnostics: benchmarks/lift_flow.py runs the lift again
    on them with parts replaced by a fixture's truth)."""
    if template is None:
        from imitator.face.topology import default_topology

        template = default_topology().template
    template = np.asarray(template, dtype=np.float64)
    if template.shape != (mm.NUM_VERTICES, 3):
        raise VideoError(
            "wrong-topology",
            f"video enrolment needs a model in the MediaPipe topology "
            f"({mm.NUM_VERTICES} vertices); this model has {template.shape[0]}",
            "Wrong topology",
        )
    t_start = time.perf_counter()
    if progress:
        progress("decoding", 0.0)
    info = probe(data, min_seconds=min_seconds, max_seconds=max_seconds)
    flow = None
    if basis is not None:
        from imitator.tracking.lift import FlowTracker, LiftConfig

        lift_config = lift_config or LiftConfig()
        flow = FlowTracker(lift_config, background=True)  # beside mediapipe, on the other core
    try:
        times, lms, face_counts, audio, stats = decode_and_track(
            data, progress, max_side=max_side, max_seconds=max_seconds, expected_duration=info.duration_s, flow=flow
        )
    finally:
        if flow is not None:
            flow.close()  # a failed decoding leaves no thread behind; after finish() this does nothing
    n = len(times)
    if n == 0:
        raise VideoError("invalid-video", "the video has no decodable frames", "Unreadable video")
    found = np.array([lm is not None for lm in lms])
    if not found.any():
        raise VideoError(
            "no-face",
            "no face was found in the video; film your face from the front, well lit, filling a good part of the frame",
            "No face",
        )
    multi = float(np.mean(face_counts >= 2)) if face_counts.size else 0.0
    if multi > MAX_MULTI_FACE_SHARE:
        raise VideoError(
            "multiple-faces",
            f"more than one face is visible in {100 * multi:.0f}% of the frames; "
            "only the person enrolling may be in the picture",
            "More than one face",
        )
    lost = 1.0 - float(found.mean())
    if lost > MAX_LOST_SHARE:
        raise VideoError(
            "face-lost",
            f"the face was lost in {100 * lost:.0f}% of the frames (at most "
            f"{100 * MAX_LOST_SHARE:.0f}% may be); keep your face in view, frontal and well lit",
            "Face lost",
        )
    # pose removal per frame (468 mesh + 10 iris points), metric scale once per clip
    idx = np.flatnonzero(found)
    pts = np.stack([image_to_model_axes(lms[i]) for i in idx])  # (K,478,3)
    poses = np.stack([pose_matrix(p, template) for p in pts])  # (K,3,4)
    if pose_sigma > 0 and len(idx) > 3:  # head pose changes slowly; the per-frame fit jitters with the landmarks
        from scipy.ndimage import gaussian_filter1d

        poses = gaussian_filter1d(poses, pose_sigma, axis=0, mode="nearest")
    norm = np.einsum("kvj,kij->kvi", pts, poses[:, :, :3]) + poses[:, None, :, 3]
    iris = np.linalg.norm(norm[:, mm.IRIS_CENTRES[0]] - norm[:, mm.IRIS_CENTRES[1]], axis=-1)
    ipd_ratio = INTERPUPILLARY_M / float(np.median(iris))
    # Metric scale: the similarity onto the (metric) template's rigid points. The iris-distance estimate is
    # recorded but only applied on request: mediapipe's iris depth is biased by ~5% on our fixture.
    scale = ipd_ratio if ipd_scale and 0.75 < ipd_ratio < 1.33 else 1.0
    norm = norm[:, : mm.NUM_VERTICES] * scale
    raw_landmarks = norm
    lifted = None
    if basis is not None:
        from imitator.tracking.lift import lift, predicted_image_points

        t_lift = time.perf_counter()
        k_of = {int(i): k for k, i in enumerate(idx)}
        own = [lms[i][: mm.NUM_VERTICES, :2] for i in idx]
        flip = np.array([1.0, -1.0])  # image y down -> model axes y up (as image_to_model_axes)

        def flow_tracks() -> tuple[np.ndarray, np.ndarray]:
            """(K,468,2) the flow's tracks in model axes (a frame it did not track: its landmarks), (K,468) accepted."""
            xy = np.stack([flow.points.get(int(i), own[k]) for k, i in enumerate(idx)])
            return xy * flip, np.stack([flow.ok.get(int(i), np.zeros(mm.NUM_VERTICES, bool)) for i in idx])

        reference = k_of.get(int(flow.reference[0])) if flow.reference is not None else None
        landmarks_2d = pts[:, : mm.NUM_VERTICES, :2]
        flow_points, flow_ok = flow_tracks()
        lifted = lift(landmarks_2d, poses, template, basis, flow_points, flow_ok, reference, lift_config)
        first_pass = (flow_points, flow_ok)
        if reference is not None:
            for _ in range(lift_config.lip_refine_passes):
                # the lips' flow again, against the fitted motion (FlowTracker.refine_lips), then the lift again
                t_refine = time.perf_counter()
                fitted = predicted_image_points(lifted) * flip
                stats["lip_refine"] = flow.refine_lips({int(i): fitted[k] for k, i in enumerate(idx)})
                if not stats["lip_refine"]["frames"]:
                    break
                flow_points, flow_ok = flow_tracks()
                stats["lip_refine"]["seconds"] = time.perf_counter() - t_refine
                lifted = lift(landmarks_2d, poses, template, basis, flow_points, flow_ok, reference, lift_config)
        if lift_inputs is not None:  # what the (last) lift used; the first pass's flow beside it
            lift_inputs.update(
                points=landmarks_2d,
                init_poses=poses,
                template=template,
                flow_points=flow_points,
                flow_ok=flow_ok,
                reference=reference,
                tracked_frames=idx,
                config=lift_config,
                first_pass_flow_points=first_pass[0],
                first_pass_flow_ok=first_pass[1],
            )
        norm = lifted.vertices.astype(np.float64)
        stats["lift_s"] = time.perf_counter() - t_lift
    # 30 fps on the video's own clock (lost frames interpolated between their neighbours)
    t0 = times[0]
    duration = float(times[-1] - t0) + (float(np.median(np.diff(times))) if n > 1 else 1.0 / FPS)
    frames = int(round(duration * FPS))
    if audio.size:
        frames = min(frames, int(audio.size / SAMPLE_RATE * FPS))
    if frames / FPS < min_seconds:
        raise VideoError(
            "clip-too-short",
            f"the clip has {frames / FPS:.2f} s of video with sound; at least {min_seconds:g} s is needed",
            "Clip too short",
        )
    out_t = t0 + np.arange(frames) / FPS
    verts = resample_times(norm, times[idx], out_t)
    if lifted is not None:
        head_poses, head_method = lifted.poses, "the lift's 2-D pose (flow-tracked upper face)"
    else:
        from imitator.tracking.lift import fit_poses_2d, upper_face_vertices

        upper = upper_face_vertices(template)
        head_poses = fit_poses_2d(pts[:, upper, :2], template[upper], poses)
        head_method = "2-D pose of mediapipe's upper-face landmarks"
    raw = {
        "landmarks": resample_times(raw_landmarks, times[idx], out_t).astype(np.float32),
        "poses": resample_times(poses, times[idx], out_t).astype(np.float32),
        "head_poses": resample_times(head_poses, times[idx], out_t).astype(np.float32),
        "head_pose_method": head_method,
    }
    if smooth_sigma > 0:
        from scipy.ndimage import gaussian_filter1d

        verts = gaussian_filter1d(verts, smooth_sigma, axis=0, mode="nearest")
    verts = verts.astype(np.float32)
    if audio.size == 0 or float(np.max(np.abs(audio))) < 1e-4:
        raise VideoError(
            "no-audio-track", "the video's audio track is empty or silent; record the clip with sound", "No audio"
        )
    audio = audio[: int(round(frames / FPS * SAMPLE_RATE))]
    if audio.size < frames / FPS * SAMPLE_RATE:
        audio = np.pad(audio, (0, int(round(frames / FPS * SAMPLE_RATE)) - audio.size))
    tpl = lifted.template if lifted is not None else neutral_template(verts)
    info_d = {
        "source": info.__dict__,
        "frames_in": n,
        "frames_skipped": stats["skipped_frames"],
        "frames_out": frames,
        "lost_share": lost,
        "geometry": lifted.info if lifted is not None else {"method": "mediapipe 3-D landmarks, pose removed"},
        "flow_ms_per_frame": stats.get("flow_ms", 0.0) / n,
        "lift_s": stats.get("lift_s", 0.0),
        "lip_refine": stats.get("lip_refine"),
        "multi_face_share": multi,
        "metric_scale": scale,
        "ipd_ratio": ipd_ratio,
        "tracked_size": stats.get("size"),
        "track_ms_per_frame": stats["track_ms"] / n,
        "decode_ms_per_frame": stats["decode_ms"] / n,
        "total_s": time.perf_counter() - t_start,
    }
    if "truncated" in stats:
        info_d["truncated"] = stats["truncated"]
    return TrackedClip(vertices=verts, audio=audio.astype(np.float32), template=tpl, info=info_d, raw=raw)
