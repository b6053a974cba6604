from __future__ import annotations

import json
from collections.abc import Iterator
from typing import BinaryIO, Literal

from fastapi import APIRouter, Depends, File, Form, Response, UploadFile
from fastapi.responses import FileResponse, StreamingResponse

from ..auth import require_owner
from ..blobs import BlobNotFound, LocalBlobStore, stored_before_row
from ..deps import Services, services
from ..engine import AnimationRequest, RenderedAnimation
from ..problems import ProblemError, not_found, problem_responses
from ..schemas import AnimationOut
from ..storage import AnimationRecord, new_id, now_iso
from ..uploads import read_upload
from ..validation import living_face_fields

router = APIRouter(prefix="/v1/animations", tags=["animations"], responses=problem_responses(401))

from imitator.runtime.outputs import EXTENSIONS, MEDIA_TYPES  # noqa: E402  (numpy only)


def animation_out(a: AnimationRecord) -> AnimationOut:
    info = json.loads(a.info) if a.info else {}
    ext = EXTENSIONS[a.format]
    return AnimationOut(
        id=a.id,
        profile_id=a.profile_id,
        profile_version=a.profile_version,
        format=a.format,
        frames=a.frames,
        fps=a.fps,
        duration_s=a.duration_s,
        urls={a.format: f"/v1/animations/{a.id}.{ext}"},
        created_at=a.created_at,
        text_alignment=info.get("text_alignment"),
        living_face=info.get("living_face"),
    )


@router.post(
    "",
    status_code=201,
    response_model=AnimationOut,
    summary="Animate speech audio",
    description="`audio`: any format the decoder reads (WAV, FLAC, MP3, OGG, M4A, ...), at most "
    "MAX_AUDIO_SECONDS. `profile_id`: omit for the shipped generic style. `format`: glb "
    "(morph-target animation; `targets=arkit` for the 52 ARKit-named shapes instead of the "
    "exact basis), npz (vertices, weights, basis, ARKit weights; with `text`, the aligned "
    "phones), phones (JSON words and phones with times), arkit (JSON ARKit-52 weights per "
    "frame), livelink (Live Link Face CSV), visemes (15 Oculus visemes per frame and "
    "segments) or vrma (a VRM Animation: VRM expression presets and the head bone, docs/vrm.md). "
    "`text`: the transcript, if known "
    "(English, up to 5000 characters): it is force-aligned to the audio and every m/b/p "
    "closes on its phones; a transcript that does not match the audio is not used (the "
    "response's `text_alignment` says so) and the animation is the audio-only one. `gestures` (default on) "
    "and `emotion` (default neutral): the living face, deterministic (the same request gives the same bytes); "
    "a bad value is a 422 (invalid-gestures / invalid-emotion) naming the field.",
    responses=problem_responses(404, 413, 422, 503),
)
def create_animation(
    response: Response,
    audio: UploadFile = File(..., description="speech audio"),
    profile_id: str | None = Form(None, description="profile; omit for the generic style"),
    format: Literal["glb", "npz", "phones", "arkit", "livelink", "visemes", "vrma"] = Form("glb"),
    targets: Literal["basis", "arkit"] = Form("basis", description="glb morph targets"),
    text: str | None = Form(None, description="the transcript (optional)"),
    gestures: str | None = Form(
        None,
        description='blinks, gaze, brows and head motion timed to the speech: "on" (the default: seed 0, every '
        'scale 1), "off" (speech only: the bytes of the speech-only output), or a JSON object '
        '{"enabled": true, "seed": 0, "blink_rate": 1.0, "head": 1.0, "brows": 1.0, "gaze": 1.0} (any subset; '
        "seed an integer in [0, 2^63), scales in [0, 3]). With a profile, its measured blink rate, head motion "
        "and brow activity.",
    ),
    emotion: str | None = Form(
        None,
        description="an expression layer over the speech: a name (neutral, the default; joy, sadness, anger, "
        'surprise, fear, disgust), "name:intensity" (intensity in [0, 1]), a JSON object {"emotion": "joy", '
        '"intensity": 0.6} or {"valence": v, "arousal": a} (each in [-1, 1]), or a JSON keyframe list '
        '[{"t": 0.0, "emotion": "joy", "intensity": 0.6}, ...] (increasing t in seconds, blended over 0.5 s)',
    ),
    character_id: str | None = Form(
        None,
        description="one of your characters (POST /v1/characters): the output is its GLB with our ARKit "
        "weights on its morph targets and the head pose on its head node (format must be glb)",
    ),
    compress: bool = Form(
        False,
        description="glb: the mesh with KHR_mesh_quantization (16-bit positions and targets, 8-bit normals; about "
        "half the bytes, vertex error under 10 um; three.js and Blender read it; docs/integrations.md)",
    ),
    owner: str = Depends(require_owner),
    svc: Services = Depends(services),
) -> AnimationOut:
    gesture_config, emotion_keys = living_face_fields(gestures, emotion)  # a 422 before the audio is decoded
    if compress and (format != "glb" or character_id):
        raise ProblemError(422, "format-unavailable", "compress: applies to format=glb without a character_id")
    character = None
    if character_id:
        if format != "glb":
            raise ProblemError(422, "format-unavailable", "character_id: a character is returned as format=glb")
        from .characters import load_character

        character = load_character(svc, owner, character_id)
    profile_dir, version, pid = None, 0, None
    if profile_id:
        found = svc.serving_profile(owner, profile_id)
        if found is None:
            raise ProblemError(404, "unknown-profile", f"unknown profile {profile_id!r}", "Unknown profile")
        p, profile_dir = found
        pid, version = p.id, p.version
    out = svc.engine.render(
        AnimationRequest(
            read_upload(audio, svc.settings.max_audio_bytes, "audio"),
            profile_dir,
            format,
            targets,
            text,
            gestures=gesture_config,
            emotion=emotion_keys,
            character=character,
            compress=compress,
        ),
        svc.settings.max_audio_seconds,
    )
    svc.metrics.animation_seconds.observe(out.animate_s)
    aid = new_id()
    key = f"animations/{aid}.{EXTENSIONS[format]}"
    with stored_before_row(svc.blobs, key):  # the row's insert fails (a database outage): the file goes too
        svc.blobs.put_bytes(key, out.data)
        rec = svc.store.create_animation(
            AnimationRecord(
                id=aid,
                owner=owner,
                profile_id=pid,
                profile_version=version,
                format=format,
                frames=out.frames,
                fps=out.fps,
                duration_s=round(out.audio_seconds, 4),
                blob_key=key,
                created_at=now_iso(),
                info=_record_info(out),
            )
        )
    svc.metrics.animations.labels(format, "profile" if profile_dir else "generic").inc()
    svc.metrics.audio_seconds.inc(out.audio_seconds)
    response.headers["Location"] = f"/v1/animations/{aid}"
    return animation_out(rec)


def _record_info(out: RenderedAnimation) -> str | None:
    info: dict[str, object] = {}
    if out.alignment is not None:
        info["text_alignment"] = out.alignment.summary()
    if out.living_face is not None:
        info["living_face"] = out.living_face
    return json.dumps(info) if info else None


def _download(animation_id: str, fmt: str, owner: str, svc: Services) -> Response:
    a = svc.store.get_animation(owner, animation_id)
    if a is None or a.format != fmt:
        raise not_found(f"{fmt} animation")
    filename = f"animation-{a.id}.{EXTENSIONS[fmt]}"
    if isinstance(svc.blobs, LocalBlobStore):  # a file on this host (or the shared directory): sendfile, ranges
        path = svc.blobs.local_path(a.blob_key)
        if not path.exists():
            raise not_found(f"{fmt} animation")
        return FileResponse(path, media_type=MEDIA_TYPES[fmt], filename=filename)
    try:  # an object store: streamed through, nothing kept on this replica
        body = svc.blobs.open(a.blob_key)
    except BlobNotFound:
        raise not_found(f"{fmt} animation") from None
    return StreamingResponse(
        _chunks(body),
        media_type=MEDIA_TYPES[fmt],
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


def _chunks(body: BinaryIO, size: int = 1 << 20) -> Iterator[bytes]:
    with body:
        while chunk := body.read(size):
            yield chunk


@router.get(
    "/{animation_id}.glb",
    response_class=FileResponse,
    summary="Download a GLB animation",
    responses={**problem_responses(404), 200: {"content": {"model/gltf-binary": {}}}},
)
def get_glb(animation_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)) -> Response:
    return _download(animation_id, "glb", owner, svc)


@router.get(
    "/{animation_id}.npz",
    response_class=FileResponse,
    summary="Download an NPZ animation",
    responses={**problem_responses(404), 200: {"content": {"application/octet-stream": {}}}},
)
def get_npz(animation_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)) -> Response:
    return _download(animation_id, "npz", owner, svc)


@router.get(
    "/{animation_id}.json",
    response_class=FileResponse,
    summary="Download a JSON animation (phones, arkit, visemes)",
    responses={**problem_responses(404), 200: {"content": {"application/json": {}}}},
)
def get_json(animation_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)) -> Response:
    a = svc.store.get_animation(owner, animation_id)
    return _download(animation_id, a.format if a is not None and EXTENSIONS[a.format] == "json" else "json", owner, svc)


@router.get(
    "/{animation_id}.csv",
    response_class=FileResponse,
    summary="Download a Live Link Face CSV",
    responses={**problem_responses(404), 200: {"content": {"text/csv": {}}}},
)
def get_csv(animation_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)) -> Response:
    return _download(animation_id, "livelink", owner, svc)


@router.get(
    "/{animation_id}.vrma",
    response_class=FileResponse,
    summary="Download a VRM Animation (VRMA)",
    responses={**problem_responses(404), 200: {"content": {"model/gltf-binary": {}}}},
)
def get_vrma(animation_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)) -> Response:
    return _download(animation_id, "vrma", owner, svc)


@router.get("/{animation_id}", response_model=AnimationOut, responses=problem_responses(404))
def get_animation(
    animation_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)
) -> AnimationOut:
    a = svc.store.get_animation(owner, animation_id)
    if a is None:
        raise not_found("animation")
    return animation_out(a)


@router.delete("/{animation_id}", status_code=204, response_class=Response, responses=problem_responses(404))
def delete_animation(
    animation_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)
) -> Response:
    a = svc.store.get_animation(owner, animation_id)
    if a is None:
        raise not_found("animation")
    svc.blobs.delete(a.blob_key)  # the file first: when it cannot go (503) the row stays, and a retry finishes
    if svc.store.delete_animation(owner, animation_id) is None:
        raise not_found("animation")
    return Response(status_code=204)
