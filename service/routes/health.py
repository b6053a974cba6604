from __future__ import annotations

from fastapi import APIRouter, Depends, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from ..deps import Services, services
from ..schemas import Health, Ready

router = APIRouter(tags=["operations"])


# healthz and readyz are coroutines: they answer on the event loop, never queued behind the worker
# threads that long animations hold (a liveness probe must not time out because the server is busy)
@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
async def healthz() -> Health:
    return Health()


@router.get("/readyz", response_model=Ready, summary="Readiness: the exported model is loaded",
            responses={503: {"model": Ready, "description": "model not loaded"}})
async def readyz(svc: Services = Depends(services)):
    e = svc.engine
    body = Ready(status="ready" if e.ready else "not ready", model_loaded=e.ready, model_dir=str(e.model_dir),
                 model_version=e.model_version, enrolment_available=e.enrolment_available,
                 detail=e.error)
    return JSONResponse(body.model_dump(), status_code=200 if e.ready else 503)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response,
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}})
def metrics(svc: Services = Depends(services)) -> Response:
    svc.metrics.model_loaded.set(1 if svc.engine.ready else 0)
    return Response(generate_latest(svc.metrics.registry), media_type=CONTENT_TYPE_LATEST)
