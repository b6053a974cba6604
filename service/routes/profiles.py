from __future__ import annotations

import json
import logging
import shutil

from fastapi import APIRouter, Depends, File, Form, Request, Response, UploadFile

from ..auth import require_owner
from ..deps import Services, services
from ..enrolment_input import write_npz_input
from ..jobs import check_owner_queue, queue_enrolment
from ..problems import ProblemError, not_found, problem_responses
from ..schemas import EnrolmentAccepted, ProfileCreate, ProfileList, ProfileOut
from ..storage import JobRecord, ProfileRecord, new_id
from ..uploads import read_upload

log = logging.getLogger("imitator.service")
router = APIRouter(prefix="/v1/profiles", tags=["profiles"], responses=problem_responses(401, 422))


def profile_out(p: ProfileRecord, job: JobRecord | None = None) -> ProfileOut:
    last = None if job is None else {"job_id": job.id, "status": job.status, "error": job.error}
    return ProfileOut(
        id=p.id,
        name=p.name,
        status=p.status,
        version=p.version,
        created_at=p.created_at,
        updated_at=p.updated_at,
        last_enrolment=last,
        gain=json.loads(p.gain) if p.gain else None,
    )


@router.post("", status_code=201, response_model=ProfileOut, summary="Create a profile (generic style until enrolled)")
def create_profile(
    body: ProfileCreate, response: Response, owner: str = Depends(require_owner), svc: Services = Depends(services)
) -> ProfileOut:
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
def delete_profile(profile_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)) -> Response:
    active = svc.store.active_job_for_profile(profile_id)  # its input goes with the profile (the job is failed)
    p = svc.store.delete_profile(owner, profile_id)
    if p is None:
        raise not_found("profile")
    if p.version_key and svc.engine.animator is not None and hasattr(svc.engine.animator, "evict_profile"):
        svc.engine.animator.evict_profile(svc.blobs.local_path(p.version_key))
    # the row is gone: the profile is deleted whatever the files do. What cannot be removed now (an unwritable
    # store) has no row left and goes with the orphan reaper's next sweep (service/blob_reaper.py)
    for key in ([f"jobs/{active.id}"] if active is not None and active.owner == owner else []) + [f"profiles/{p.id}"]:
        try:
            svc.blobs.delete(key)
        except OSError as e:
            log.warning("profile %s deleted; %s stays until the blob reaper's sweep: %s", p.id, key, e)
    svc.dispatcher.wake()  # stops a running enrolment worker for this profile
    return Response(status_code=204)


MAX_ENROLMENT_CLIPS = 16


@router.post(
    "/{profile_id}/enrolment",
    status_code=202,
    response_model=EnrolmentAccepted,
    summary="Enrol a profile from reference clips and their speech",
    description="`clip` (repeatable, up to 16): NPZ with `vertices` (T,V,3) metres in the model topology, "
    "optional `fps` (default 30; other rates are resampled) and `template` (V,3); `audio` "
    "(repeatable): each NPZ clip's speech, any format the decoder reads, paired with the clips "
    "in order. Or every `clip` a talking-head video with its audio track (mp4, mov, webm, mkv; "
    "no `audio` parts). Several clips of one person adapt better than one; one long clip is "
    "split at its pauses into sentence-sized references. Everything is validated before "
    "anything is stored; the adaptation runs in a background job (poll GET /v1/jobs/{job_id}; "
    "video stages decoding, tracking, adapting, exporting; face problems fail the job with a "
    "`problem`). The finished job reports the held-out loss of the generic style and of the "
    "profile (`result.gain`).",
    responses=problem_responses(404, 409, 413, 429, 503),
)
def enrol(
    profile_id: str,
    request: Request,
    response: Response,
    clip: list[UploadFile] = File(
        ...,
        description="NPZ reference clips, or videos with sound (mp4, mov, webm, "
        "mkv); repeat the field for several clips",
    ),
    audio: list[UploadFile] | None = File(
        None, description="each NPZ clip's speech, in the clips' order (a video's own audio track is used)"
    ),
    neutral_seconds: float = Form(
        0.0,
        description="videos only: each video starts with this many seconds "
        "(0.5-3) of the person's relaxed face, lips closed, silent, before speaking; "
        "its mean is the profile's neutral face. 0 (default): no hold, the neutral "
        "face is estimated from the speech, less accurately",
    ),
    owner: str = Depends(require_owner),
    svc: Services = Depends(services),
) -> EnrolmentAccepted:
    s = svc.settings
    p = svc.store.get_profile(owner, profile_id)
    if p is None:
        raise not_found("profile")
    num_vertices = svc.engine.require_enrolment()
    if svc.store.active_job_for_profile(p.id) is not None:
        raise ProblemError(409, "enrolment-in-progress", "this profile already has an enrolment queued or running")
    if request.app.state.draining.is_set():
        raise ProblemError(
            503, "shutting-down", "the server is stopping; send the enrolment again", headers={"Retry-After": "10"}
        )
    check_owner_queue(svc, owner)  # 429 before the uploads are decoded
    audio = audio or []
    n = len(clip)
    if n > MAX_ENROLMENT_CLIPS:
        raise ProblemError(
            422, "too-many-clips", f"{n} clips were sent; at most {MAX_ENROLMENT_CLIPS} per enrolment", "Too many clips"
        )
    clips_bytes = [read_upload(f, s.max_clip_bytes, "clip") for f in clip]
    if sum(map(len, clips_bytes)) > s.max_clip_bytes:
        raise ProblemError(
            413, "payload-too-large", f"the clips together are larger than {s.max_clip_bytes / 2**20:.2f} MB"
        )
    from ..video_enrolment import check_neutral_seconds, is_video_upload, queue_video_enrolment  # numpy + PyAV

    is_video = [is_video_upload(b, f.filename) for b, f in zip(clips_bytes, clip, strict=True)]
    if any(is_video):
        if not all(is_video):
            raise ProblemError(
                422, "mixed-clips", "send either videos or NPZ clips in one enrolment, not both", "Mixed clip kinds"
            )
        if audio:
            raise ProblemError(
                422,
                "validation-error",
                "audio: video clips carry their own audio track; send no `audio` parts with videos",
                "Invalid request",
            )
        job_id = queue_video_enrolment(
            svc, owner, p, clips_bytes, [f.filename for f in clip], num_vertices, check_neutral_seconds(neutral_seconds)
        )
        response.headers["Location"] = f"/v1/jobs/{job_id}"
        return EnrolmentAccepted(job_id=job_id, profile_id=p.id, status="queued")
    if neutral_seconds != 0:
        raise ProblemError(
            422,
            "validation-error",
            "neutral_seconds: only video clips have a neutral hold; an NPZ clip gives its neutral face as `template`",
            "Invalid request",
        )
    if len(audio) != n:
        what = (
            "the clip's speech is required with an NPZ clip (send a video with sound to use its own audio track)"
            if not audio and n == 1
            else f"each NPZ clip needs its own audio, paired in order: got {n} clip(s) and {len(audio)} audio part(s)"
        )
        raise ProblemError(422, "validation-error", f"audio: {what}", "Invalid request")
    job_id = new_id()
    input_key = f"jobs/{job_id}/input.npz"
    staging = svc.blobs.new_staging_dir(f"upload-{job_id}")
    try:
        write_npz_input(staging / "input.npz", clips_bytes, audio, num_vertices, s)
        svc.blobs.put_file(input_key, staging / "input.npz")
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    queue_enrolment(svc, owner, p.id, job_id, input_key)
    response.headers["Location"] = f"/v1/jobs/{job_id}"
    return EnrolmentAccepted(job_id=job_id, profile_id=p.id, status="queued")
