from __future__ import annotations

import io
from typing import Optional

import numpy as np
from fastapi import APIRouter, Depends, File, Response, UploadFile

from ..auth import require_owner
from ..deps import Services, services
from ..jobs import queue_enrolment
from ..problems import ProblemError, not_found, problem_responses
from ..schemas import EnrolmentAccepted, ProfileCreate, ProfileList, ProfileOut
from ..storage import ProfileRecord, new_id
from ..validation import decode_audio_checked, load_clip, match_clip_and_audio

router = APIRouter(prefix="/v1/profiles", tags=["profiles"], responses=problem_responses(401, 422))


def profile_out(p: ProfileRecord, job=None) -> ProfileOut:
    last = None if job is None else {"job_id": job.id, "status": job.status, "error": job.error}
    return ProfileOut(id=p.id, name=p.name, status=p.status, version=p.version,
                      created_at=p.created_at, updated_at=p.updated_at, last_enrolment=last)


@router.post("", status_code=201, response_model=ProfileOut, summary="Create a profile (generic style until enrolled)")
def create_profile(body: ProfileCreate, response: Response, owner: str = Depends(require_owner),
                   svc: Services = Depends(services)) -> ProfileOut:
    p = svc.store.create_profile(owner, body.name.strip())
    response.headers["Location"] = f"/v1/profiles/{p.id}"
    return profile_out(p, svc.store.latest_jobs([p.id]).get(p.id))


@router.get("", response_model=ProfileList, summary="List your profiles")
def list_profiles(owner: str = Depends(require_owner), svc: Services = Depends(services)) -> ProfileList:
    profiles = svc.store.list_profiles(owner)
    jobs = svc.store.latest_jobs([p.id for p in profiles])
    return ProfileList(profiles=[profile_out(p, jobs.get(p.id)) for p in profiles])


@router.get("/{profile_id}", response_model=ProfileOut, responses=problem_responses(404))
def get_profile(profile_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)) -> ProfileOut:
    p = svc.store.get_profile(owner, profile_id)
    if p is None:
        raise not_found("profile")
    return profile_out(p, svc.store.latest_jobs([p.id]).get(p.id))


@router.delete("/{profile_id}", status_code=204, response_class=Response, responses=problem_responses(404))
def delete_profile(profile_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)):
    p = svc.store.delete_profile(owner, profile_id)
    if p is None:
        raise not_found("profile")
    if p.version_key and svc.engine.animator is not None and hasattr(svc.engine.animator, "evict_profile"):
        svc.engine.animator.evict_profile(svc.blobs.local_path(p.version_key))
    svc.blobs.delete(f"profiles/{p.id}")
    svc.dispatcher.wake()  # stops a running enrolment worker for this profile
    return Response(status_code=204)


def _read_upload(f: UploadFile, limit: int, what: str) -> bytes:
    data = f.file.read(limit + 1)
    if len(data) > limit:
        raise ProblemError(413, "payload-too-large", f"the {what} is larger than {limit / 2**20:.2f} MB")
    return data


@router.post("/{profile_id}/enrolment", status_code=202, response_model=EnrolmentAccepted,
             summary="Enrol a profile from a reference clip and its speech",
             description="`clip`: NPZ with `vertices` (T,V,3) metres in the model topology, optional `fps` "
                         "(default 30; other rates are resampled) and `template` (V,3). `audio`: the clip's "
                         "speech, any format the decoder reads. Validated completely before anything is stored; "
                         "the adaptation runs in a background job (poll GET /v1/jobs/{job_id}). Or `clip` = a talking-head "
                         "video with its audio track (mp4, mov, webm, mkv; no `audio` part): the API checks the "
                         "container, streams and duration; face tracking runs in the job (stages decoding, tracking, "
                         "adapting, exporting; face problems fail the job with a `problem`).",
             responses=problem_responses(404, 409, 413, 503))
def enrol(profile_id: str, response: Response,
          clip: UploadFile = File(..., description="NPZ reference clip, or a video with sound (mp4, mov, webm, mkv)"),
          audio: Optional[UploadFile] = File(None, description="the clip's speech (required with an NPZ clip; "
                                             "a video's own audio track is used)"),
          owner: str = Depends(require_owner), svc: Services = Depends(services)) -> EnrolmentAccepted:
    s = svc.settings
    p = svc.store.get_profile(owner, profile_id)
    if p is None:
        raise not_found("profile")
    num_vertices = svc.engine.require_enrolment()
    if svc.store.active_job_for_profile(p.id) is not None:
        raise ProblemError(409, "enrolment-in-progress", "this profile already has an enrolment queued or running")
    clip_bytes = _read_upload(clip, s.max_clip_bytes, "clip")
    from ..video_enrolment import is_video_upload, queue_video_enrolment  # numpy + PyAV only
    if is_video_upload(clip_bytes, clip.filename):
        job_id = queue_video_enrolment(svc, owner, p, clip_bytes, clip.filename, num_vertices)
        response.headers["Location"] = f"/v1/jobs/{job_id}"
        return EnrolmentAccepted(job_id=job_id, profile_id=p.id, status="queued")
    if audio is None:
        raise ProblemError(422, "validation-error", "audio: the clip's speech is required with an NPZ clip "
                           "(send a video with sound to use its own audio track)", "Invalid request")
    audio_bytes = _read_upload(audio, s.max_audio_bytes, "audio")
    vc = load_clip(clip_bytes, num_vertices, s.min_clip_seconds, s.max_clip_seconds,
                   max_array_bytes=4 * s.max_clip_bytes + 2**26)
    del clip_bytes
    samples = decode_audio_checked(audio_bytes, s.max_audio_seconds, what="audio")
    verts, samples = match_clip_and_audio(vc, samples, s.min_clip_seconds)
    job_id = new_id()
    input_key = f"jobs/{job_id}/input.npz"
    buf = io.BytesIO()
    arrays = {"vertices": verts, "audio": samples, "source_fps": np.float32(vc.source_fps)}
    if vc.template is not None:
        arrays["template"] = vc.template
    np.savez(buf, **arrays)
    svc.blobs.put_bytes(input_key, buf.getvalue())
    queue_enrolment(svc, owner, p.id, job_id, input_key)
    response.headers["Location"] = f"/v1/jobs/{job_id}"
    return EnrolmentAccepted(job_id=job_id, profile_id=p.id, status="queued")
