from __future__ import annotations

import json

from fastapi import APIRouter, Depends

from ..auth import require_owner
from ..deps import Services, services
from ..problems import not_found, problem_responses
from ..schemas import JobOut
from ..storage import JobRecord

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], responses=problem_responses(401, 404))


def job_out(j: JobRecord) -> JobOut:
    from ..video_enrolment import job_problem

    error, problem = job_problem(j.error)
    return JobOut(
        id=j.id,
        profile_id=j.profile_id,
        kind=j.kind,
        status=j.status,
        progress=j.progress,
        stage=j.stage,
        error=error,
        problem=problem,
        result=json.loads(j.result) if j.result else None,
        created_at=j.created_at,
        updated_at=j.updated_at,
    )


@router.get("/{job_id}", response_model=JobOut, summary="Enrolment job status")
def get_job(job_id: str, owner: str = Depends(require_owner), svc: Services = Depends(services)) -> JobOut:
    j = svc.store.get_job(job_id, owner=owner)
    if j is None:
        raise not_found("job")
    return job_out(j)
