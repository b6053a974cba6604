"""Synthetic talking videos with known ground truth, made from a real photo.

The photo is ``skimage.data.astronaut()`` (the same face the model template was built from), cropped
around the face and scaled to ``size`` px. mediapipe gives the photo's 468 landmark pixels; a similarity
fitted on the rigid vertices maps template space (metres) into the image. Each frame's ground-truth mesh
(the articulatory rig driven by a corpus sentence's phones in a speaker's style, on the default template),
plus a mild head motion, is projected into the image, and the photo is warped piecewise-affinely over the
mesh triangles (one dense cv2.remap per frame; outside the face the head motion's global affine). The
mouth opening (not triangulated) is painted as a dark mouth interior. Muxed with the sentence's speech
by PyAV: h264 + aac, 30 fps.

    video_bytes, truth = make_fixture(seconds=4.0)      # truth.vertices (T,468,3) m, truth.audio 16 kHz

Non-verbal truth (tests/test_nonverbal.py): ``with_blinks(truth, rate_per_min, seed)`` adds blinks at known frames
(the eyeBlink targets of face.arkit's gesture basis, shaped by face.gestures.blink_curve), and ``head_degrees``
sets the head motion's amplitude; ``truth.head_pose_deg`` is the rendered head rotation [yaw, pitch, roll].
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field, replace
from fractions import Fraction
from functools import lru_cache
from pathlib import Path

import numpy as np

from imitator.face import mediapipe_mesh as mm
from imitator.tracking.video import FPS, SAMPLE_RATE, image_to_model_axes, umeyama

MOUTH_COLOUR = (52, 18, 24)
DEFAULT_CORPUS = Path(__file__).resolve().parent.parent / "data" / "corpus"


@dataclass
class Truth:
    vertices: np.ndarray  # (T,468,3) float32 m, template space, pose-free
    audio: np.ndarray  # (S,) float32 16 kHz
    template: np.ndarray  # (468,3) the neutral face the motion was made on
    text: str
    source: str
    blinks: list = field(default_factory=list)  # (first frame, duration s) of each blink added by with_blinks
    head_pose_deg: np.ndarray | None = None  # (T,3) [yaw, pitch, roll] degrees rendered (make_fixture with motion)


@lru_cache(maxsize=4)
def photo(size: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """(image (size,size,3) uint8, landmarks (478,3) pixels) of the astronaut's face, cropped and scaled."""
    import cv2
    import skimage.data

    from imitator.tracking.video import FaceTracker

    img = skimage.data.astronaut()
    with FaceTracker(static=True, max_faces=1) as tr:
        lm = tr.process(img)[0]
    x0, x1 = lm[:, 0].min(), lm[:, 0].max()
    y0, y1 = lm[:, 1].min(), lm[:, 1].max()
    cx, cy, half = (x0 + x1) / 2, (y0 + y1) / 2 + 0.05 * (y1 - y0), 0.95 * max(x1 - x0, y1 - y0)
    M = np.array(
        [
            [size / (2 * half), 0, -(cx - half) * size / (2 * half)],
            [0, size / (2 * half), -(cy - half) * size / (2 * half)],
        ]
    )
    crop = cv2.warpAffine(img, M, (size, size), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    with FaceTracker(static=True, max_faces=1) as tr:
        lm = tr.process(crop)[0]
    return crop, lm


def projection(template: np.ndarray, landmarks: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity template space -> model-axis image space (x px right, y px up), fitted on rigid vertices."""
    pts = image_to_model_axes(landmarks[: mm.NUM_VERTICES])
    r = np.asarray(mm.RIGID_VERTICES)
    return umeyama(template[r].astype(np.float64), pts[r])


def _rot(yaw, pitch, roll):
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _head_waves(num_frames: int, seed: int, degrees: float, pixels: float) -> tuple[np.ndarray, np.ndarray]:
    """((T,3) radians [yaw, pitch, roll], (T,2) px): slow sinusoids; pitch and roll at 0.7 of the yaw's amplitude."""
    rng = np.random.default_rng(seed)
    f = rng.uniform(0.15, 0.5, 5)
    ph = rng.uniform(0, 2 * np.pi, 5)
    t = np.arange(num_frames) / FPS
    a = np.deg2rad(degrees) * np.sin(2 * np.pi * f[:3, None] * t + ph[:3, None])
    tr = pixels * np.sin(2 * np.pi * f[3:, None] * t + ph[3:, None])
    return (a * np.array([1.0, 0.7, 0.7])[:, None]).T, tr.T


def head_angles(num_frames: int, seed: int = 0, degrees: float = 3.0) -> np.ndarray:
    """(T,3) degrees [yaw, pitch, roll] of head_motion's rotations (R = Rz(roll) Ry(yaw) Rx(pitch): for a few
    degrees the order changes the angles by under 1 %, so these are face.gestures' yaw/pitch/roll)."""
    return np.rad2deg(_head_waves(num_frames, seed, degrees, 0.0)[0])


def head_motion(num_frames: int, seed: int = 0, degrees: float = 3.0, pixels: float = 6.0):
    """Per-frame (R (3,3), t (2,) px): slow sinusoids, a few degrees and pixels."""
    a, tr = _head_waves(num_frames, seed, degrees, pixels)
    return [(_rot(a[k, 0], a[k, 1], a[k, 2]), tr[k]) for k in range(num_frames)]


def blink_frames(num_frames: int, rate_per_min: float, seed: int = 0, fps: int = FPS) -> list[int]:
    """First frames of blinks at ``rate_per_min``: intervals of 60/rate s jittered by +-30 %, none in the first or
    last half second (a blink cut by the clip's ends is not a whole one)."""
    rng = np.random.default_rng(seed)
    mean = 60.0 / rate_per_min
    frames, t = [], rng.uniform(0.5, 0.5 + mean)
    while t < num_frames / fps - 0.5 - 0.5:
        frames.append(int(round(t * fps)))
        t += mean * rng.uniform(0.7, 1.3)
    return frames


def with_blinks(truth: Truth, rate_per_min: float, seed: int = 0, duration_s: float = 0.3) -> Truth:
    """``truth`` with blinks at ``rate_per_min`` (blink_frames) added: both lids by face.arkit's eyeBlink targets
    (they meet at weight 1), each shaped by face.gestures.blink_curve."""
    from imitator.face.arkit import ARKIT_NAMES, build_arkit_basis
    from imitator.face.gestures import blink_curve

    T = len(truth.vertices)
    basis = build_arkit_basis(truth.template, gestures=True)
    lids = basis[ARKIT_NAMES.index("eyeBlinkLeft")] + basis[ARKIT_NAMES.index("eyeBlinkRight")]
    starts = blink_frames(T, rate_per_min, seed)
    w = np.zeros(T)
    for f0 in starts:
        w = np.maximum(w, blink_curve((np.arange(T) - f0) / FPS, duration_s))
    verts = truth.vertices + (w[:, None, None] * lids[None]).astype(np.float32)
    return replace(truth, vertices=verts, blinks=[(f, duration_s) for f in starts])


class Warper:
    """Piecewise-affine warp of one source image over fixed source triangles, dense per frame."""

    def __init__(self, image: np.ndarray, src_points: np.ndarray, faces: np.ndarray):
        self.image = image
        self.src = np.asarray(src_points, dtype=np.float64)[:, :2]
        self.faces = np.asarray(faces, dtype=np.int32)
        h, w = image.shape[:2]
        self.grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1)

    def warp(self, dst_points: np.ndarray, background: np.ndarray) -> np.ndarray:
        """dst_points (V,2) pixels; background (2,3) affine dst -> src for pixels outside the mesh."""
        import cv2

        h, w = self.image.shape[:2]
        dst = np.asarray(dst_points, dtype=np.float64)[:, :2]
        tri_d = dst[self.faces]  # (F,3,2)
        tri_s = self.src[self.faces]
        D = np.concatenate([tri_d, np.ones(tri_d.shape[:2] + (1,))], axis=2)  # (F,3,3)
        Mt = np.linalg.pinv(D) @ tri_s  # (F,3,2): src = [x y 1] @ Mt
        ids = np.zeros((h, w), np.uint16)
        pts = np.round(tri_d * 16).astype(np.int32)
        for k in range(len(self.faces)):
            cv2.fillConvexPoly(ids, pts[k], k + 1, lineType=cv2.LINE_8, shift=4)
        Mall = np.concatenate([np.asarray(background, np.float64).T[None], Mt], axis=0)  # (F+1,3,2)
        M = Mall[ids]  # (h,w,3,2)
        g = self.grid
        mx = g[..., 0] * M[..., 0, 0] + g[..., 1] * M[..., 1, 0] + M[..., 2, 0]
        my = g[..., 0] * M[..., 0, 1] + g[..., 1] * M[..., 1, 1] + M[..., 2, 1]
        return cv2.remap(
            self.image, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        )


def image_points(
    vertices: np.ndarray,
    template: np.ndarray,
    size: int = 512,
    seed: int = 0,
    motion: bool = True,
    head_degrees: float = 3.0,
):
    """Yield each frame's (468,2) image pixels (x right, y down) of ``vertices`` (T,468,3) in the rendered video:
    the photo's similarity and the head motion, as render_frames warps them (also the ground truth of where every
    vertex is seen: benchmarks/lift_flow.py)."""
    _, lm = photo(size)
    s, R, t = projection(template, lm)
    centre = template[mm.RIGID_VERTICES].mean(0)
    moves = head_motion(len(vertices), seed, head_degrees) if motion else [(np.eye(3), np.zeros(2))] * len(vertices)
    for k, v in enumerate(vertices):
        Rh, th = moves[k]
        vm = (v - centre) @ Rh.T + centre
        q = s * vm @ R.T + t  # model axes, pixel units
        yield np.stack([q[:, 0] + th[0], -q[:, 1] + th[1]], axis=1)


def render_frames(
    vertices: np.ndarray,
    template: np.ndarray,
    size: int = 512,
    seed: int = 0,
    motion: bool = True,
    head_degrees: float = 3.0,
):
    """Yield RGB frames (size,size,3) uint8 of the photo performing ``vertices`` (T,468,3), the head turning by
    head_motion(T, seed, head_degrees) when ``motion``."""
    import cv2

    from imitator.face.topology import default_topology

    img, lm = photo(size)
    warper = Warper(img, lm[: mm.NUM_VERTICES], default_topology().faces)
    src_xy = lm[: mm.NUM_VERTICES, :2]
    lip_poly = np.array(mm.INNER_UPPER + mm.INNER_LOWER[::-1][1:-1])
    for dst in image_points(vertices, template, size, seed, motion, head_degrees):
        # global affine dst -> src for the background (least squares on all vertices)
        A = np.concatenate([dst, np.ones((len(dst), 1))], 1)
        bg = np.linalg.lstsq(A, src_xy, rcond=None)[0].T  # (2,3)
        frame = warper.warp(dst, bg)
        cv2.fillPoly(frame, [np.round(dst[lip_poly] * 16).astype(np.int32)], MOUTH_COLOUR, cv2.LINE_AA, shift=4)
        yield frame


def write_video(frames, audio: np.ndarray | None, fps: int = FPS, container: str = "mp4", crf: int = 18) -> bytes:
    """Frames (iterable of HxWx3 uint8) + optional 16 kHz mono audio -> h264/aac (mp4, mov, mkv) or
    vp8... no: h264 + opus for webm is not allowed, so webm uses vp9 if available else vp8 (+ opus)."""
    import av

    buf = io.BytesIO()
    fmt = {"mp4": "mp4", "mov": "mov", "mkv": "matroska", "webm": "webm"}[container]
    out = av.open(buf, mode="w", format=fmt)
    vcodec = "libvpx" if container == "webm" else "libx264"
    it = iter(frames)
    first = next(it)
    vs = out.add_stream(vcodec, rate=fps)
    vs.width, vs.height = first.shape[1], first.shape[0]
    vs.pix_fmt = "yuv420p"
    if vcodec == "libx264":
        vs.options = {"crf": str(crf), "preset": "veryfast"}
    else:
        vs.options = {"crf": "10", "b": "2M", "deadline": "realtime", "cpu-used": "8"}
    as_ = None
    if audio is not None:
        acodec = "libopus" if container == "webm" else "aac"
        rate = 48000 if acodec == "libopus" else SAMPLE_RATE
        as_ = out.add_stream(acodec, rate=rate)
        as_.layout = "mono"

    def vframes():
        yield first
        yield from it

    for img in vframes():
        f = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
        for p in vs.encode(f):
            out.mux(p)
    for p in vs.encode(None):
        out.mux(p)
    if as_ is not None:
        from av.audio.resampler import AudioResampler

        a = np.clip(np.asarray(audio, np.float32), -1, 1).reshape(1, -1)
        src = av.AudioFrame.from_ndarray(a, format="flt", layout="mono")
        src.sample_rate = SAMPLE_RATE
        src.pts = 0
        rs = AudioResampler(
            format=as_.codec_context.format.name if as_.codec_context.format else "fltp",
            layout="mono",
            rate=as_.codec_context.sample_rate,
        )
        frames_a = rs.resample(src) + rs.resample(None)
        pos = 0
        for fa in frames_a:  # explicit pts (samples): the encoder's priming is then signalled properly
            fa.pts, fa.time_base = pos, Fraction(1, fa.sample_rate)
            pos += fa.samples
            for p in as_.encode(fa):
                out.mux(p)
        for p in as_.encode(None):
            out.mux(p)
    out.close()
    return buf.getvalue()


# ---------------------------------------------------------------- ground-truth motion
@lru_cache(maxsize=1)
def photo_template() -> np.ndarray:
    """The photo's own face as a template: build_template's steps (frontalise, 63 mm IPD) without the
    neutralisation, i.e. smiling with the mouth slightly open. Animating this face makes the rest frame
    of the fixture the unwarped photo (no warp artefacts from closing a smiling mouth)."""
    import skimage.data

    from imitator.face.build_template import INTERPUPILLARY_M as IPD
    from imitator.face.build_template import detect_landmarks, frontalise

    lm = detect_landmarks(skimage.data.astronaut())
    pts = np.stack([lm[:, 0], -lm[:, 1], -lm[:, 2]], axis=1)
    allp = frontalise(np.concatenate([pts[: mm.NUM_VERTICES], pts[list(mm.IRIS_CENTRES)]]))
    p, iris = allp[: mm.NUM_VERTICES], allp[mm.NUM_VERTICES :]
    return (p * (IPD / np.linalg.norm(iris[0] - iris[1]))).astype(np.float32)


def corpus_truth(
    corpus: Path = DEFAULT_CORPUS,
    speaker: str | None = None,
    names: list | None = None,
    seconds: float | None = None,
    name: str | None = None,
    template: np.ndarray | None = None,
) -> Truth:
    """Corpus sentences' phones + speech, re-animated by the rig in their speaker's style on the default
    template (the photo's own face). Sentences (``names``, default seq000, seq001, ... of the speaker)
    are joined until ``seconds`` is reached, then cut to it."""
    from imitator.corpus import format as cf
    from imitator.corpus.style import SpeakingStyle, animate
    from imitator.face.rig import Rig
    from imitator.face.topology import default_topology

    man = cf.read_manifest(corpus)
    spk = next(s for s in man.speakers if speaker is None or s.id == speaker)
    style = SpeakingStyle(**spk.extra["style"])
    tpl = default_topology().template if template is None else np.asarray(template, np.float32)
    rig = Rig(tpl)
    names = [name] if name else (names or cf.sequence_names(corpus, spk.id))
    verts, audio, texts, used = [], [], [], []
    for nm in names:
        seq = cf.read_sequence(corpus, spk.id, nm)
        frames = int(seq.audio.size / SAMPLE_RATE * FPS)
        verts.append(animate(rig, tpl, list(seq.phones), np.asarray(seq.phone_times), frames, FPS, style))
        audio.append(seq.audio[: int(round(frames / FPS * SAMPLE_RATE))].astype(np.float32))
        texts.append(seq.text)
        used.append(nm)
        if seconds is not None and sum(len(v) for v in verts) >= seconds * FPS:
            break
    v, a = np.concatenate(verts), np.concatenate(audio)
    if seconds is not None:
        frames = min(len(v), int(round(seconds * FPS)))
        v, a = v[:frames], a[: int(round(frames / FPS * SAMPLE_RATE))]
    return Truth(v.astype(np.float32), a, tpl.astype(np.float32), " ".join(texts), f"{spk.id}/{'+'.join(used)}")


def tts_truth(
    text: str = "Bob bought a big map of the moon and put it up by the window, before Pam came back home.",
    seed: int = 0,
    seconds: float | None = None,
) -> Truth:
    """Without a corpus: synthesise the sentence (first available voice) and animate a sampled style."""
    from imitator.corpus.style import animate, sample_style
    from imitator.corpus.tts.synthesize import synthesize
    from imitator.corpus.tts.voice import Voice
    from imitator.face.rig import Rig
    from imitator.face.topology import default_topology

    utt = synthesize(text, Voice("espeak", "en-us+m3"))
    tpl = default_topology().template
    frames = int(round(utt.audio.size / SAMPLE_RATE * FPS))
    verts = animate(Rig(tpl), tpl, utt.phones, utt.phone_times, frames, FPS, sample_style(np.random.default_rng(seed)))
    audio = utt.audio.astype(np.float32)
    if seconds is not None:
        frames = min(frames, int(round(seconds * FPS)))
        verts, audio = verts[:frames], audio[: int(round(frames / FPS * SAMPLE_RATE))]
    return Truth(verts.astype(np.float32), audio, tpl.astype(np.float32), text, "tts")


def default_truth(seconds: float | None = 4.0, **kw) -> Truth:
    if (DEFAULT_CORPUS / "manifest.json").exists():
        return corpus_truth(seconds=seconds, **kw)
    return tts_truth(seconds=seconds)


def make_fixture(
    seconds: float | None = 4.0,
    truth: Truth | None = None,
    size: int = 512,
    seed: int = 0,
    motion: bool = True,
    audio: bool = True,
    container: str = "mp4",
    faces: int = 1,
    blank_share: float = 0.0,
    head_degrees: float = 3.0,
) -> tuple[bytes, Truth]:
    """(video bytes, Truth). ``faces=2`` shows the face twice side by side; ``blank_share`` blanks that
    share of the frames (face lost); ``audio=False`` writes no audio track; ``head_degrees``: the head motion's
    yaw amplitude (pitch and roll 0.7 of it), recorded in the returned truth's head_pose_deg."""
    truth = truth or default_truth(seconds)
    T = len(truth.vertices)
    truth = replace(truth, head_pose_deg=head_angles(T, seed, head_degrees) if motion else np.zeros((T, 3)))
    frames = render_frames(
        truth.vertices, truth.template, size=size, seed=seed, motion=motion, head_degrees=head_degrees
    )
    blank = set(range(int(T * 0.3), int(T * 0.3) + int(round(blank_share * T)))) if blank_share > 0 else set()

    def post(it):
        for k, f in enumerate(it):
            if k in blank:
                f = np.full_like(f, 128)
            if faces == 2:
                f = np.concatenate([f[:, size // 4 : 3 * size // 4]] * 2, axis=1)
            yield f

    data = write_video(post(frames), truth.audio if audio else None, container=container)
    return data, truth
