"""Request/response models (the public API's JSON shapes)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

ProfileStatus = Literal["generic", "enrolling", "ready", "failed"]
JobStatus = Literal["queued", "running", "succeeded", "failed"]
AnimationFormat = Literal["glb", "npz", "phones", "arkit", "livelink", "visemes", "vrma"]


class ProfileCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(..., min_length=1, max_length=200, pattern=r"\S", examples=["Ada"])


class ProfileOut(BaseModel):
    id: str
    name: str
    status: ProfileStatus = Field(
        description="generic: never enrolled (generic style); enrolling: a job is "
        "queued or running; ready: an enrolment succeeded and its version serves (a "
        "later failed attempt shows in last_enrolment); failed: no enrolment has "
        "succeeded yet and the latest failed (the generic style serves)"
    )
    version: int = Field(description="serving version; 0 = generic style")
    created_at: str
    updated_at: str
    last_enrolment: dict | None = Field(None, description="the latest enrolment job: {job_id, status, error}")
    gain: dict | None = Field(
        None,
        description="the serving version's enrolment gain on the references' held-out "
        "part: holdout_loss_generic, holdout_loss_profile, relative_change, basis "
        "(adapted, or generic when adaptation did not help)",
    )


class ProfileList(BaseModel):
    profiles: list[ProfileOut]


class EnrolmentAccepted(BaseModel):
    job_id: str
    profile_id: str
    status: JobStatus = "queued"


class JobOut(BaseModel):
    id: str
    profile_id: str
    kind: str
    status: JobStatus
    progress: float = Field(ge=0, le=1)
    stage: str
    error: str | None = None
    problem: dict | None = Field(
        None,
        description="for a failed video enrolment whose video was unusable "
        "(no-face, multiple-faces, face-lost, no-audio-track, clip-too-short, speech-in-neutral-hold, ...): "
        "the RFC 9457 problem (status 422)",
    )
    result: dict | None = Field(
        None,
        description="a succeeded enrolment: {gain: {holdout_loss_generic, "
        "holdout_loss_profile, relative_change, basis, ...}, n_clips (references after "
        "splitting at pauses), n_uploaded_clips, clip_seconds, template_sealing, neutral_face (videos: from "
        "the neutral hold or estimated), nonverbal (the person's measured blink rate, head motion and brows: {style, "
        "provenance: measured or generic with the reason per field})}",
    )
    created_at: str
    updated_at: str


class AnimationOut(BaseModel):
    id: str
    profile_id: str | None
    profile_version: int
    format: AnimationFormat
    frames: int
    fps: int
    duration_s: float
    urls: dict[str, str]
    created_at: str
    text_alignment: dict | None = Field(
        None,
        description='with `text`: {"used": true, "phones": N, "score": s} '
        'or {"used": false, "reason": "..."} (then the animation is audio-only)',
    )
    living_face: dict | None = Field(
        None,
        description='with gestures or an emotion: {"gestures": true, "seed": 0, "emotion": false, "blinks": 4} '
        "(what the layers did); absent for a speech-only animation",
    )


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Ready(BaseModel):
    status: Literal["ready", "not ready"]
    model_loaded: bool
    model_dir: str
    model_version: str | None = None
    enrolment_available: bool = False
    storage_writable: bool = True
    # fleet mode / a database server: None where there is none to check (SQLite; embedded jobs)
    database_reachable: bool | None = None
    broker_reachable: bool | None = None
    detail: str | None = None
