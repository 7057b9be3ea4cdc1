"""GET /v1/jobs/{id}: a fine-tune job's state and progress."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from service.deps import ReadPrincipal, ServicesDep
from service.jobs import Job
from service.schemas.responses import AUTH_ERRORS, JobOut, error_responses

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], responses=error_responses(*AUTH_ERRORS, 404, 422))


def job_out(job: Job) -> JobOut:
    return JobOut(
        id=job.id,
        vehicle_type=job.vehicle_type,
        base=job.base,
        state=job.state.value,
        stage=job.stage,
        progress=job.progress,
        message=job.message,
        result=job.result,
        created_s=job.created_s,
        started_s=job.started_s,
        finished_s=job.finished_s,
    )


@router.get("/{job_id}", response_model=JobOut, summary="a fine-tune job")
async def get_job(job_id: str, services: ServicesDep, _: ReadPrincipal) -> JobOut:
    job = services.jobs.get(job_id)
    if job is None:
        raise HTTPException(404, detail=f"unknown job {job_id!r}")
    return job_out(job)
