"""GET /v1/jobs and /v1/jobs/{id}: fine-tune jobs' state and progress (kept across restarts)."""

from __future__ import annotations

import json

from fastapi import APIRouter, HTTPException, Query

from service.deps import ReadPrincipal, ServicesDep
from service.jobs import Job
from service.schemas.responses import AUTH_ERRORS, JobList, JobOut, error_responses

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], responses=error_responses(*AUTH_ERRORS, 422))
MAX_LIST = 1000


def job_out(job: Job) -> JobOut:
    return JobOut(
        id=job.id,
        vehicle_type=job.vehicle_type,
        base=job.base,
        activate=job.activate,
        state=job.state.value,
        stage=job.stage,
        progress=job.progress,
        message=job.message,
        result=job.result,
        created_s=job.created_s,
        started_s=job.started_s,
        finished_s=job.finished_s,
        method=job.method,
        gate=json.loads(job.gate) if job.gate else None,
    )


@router.get("", response_model=JobList, summary="fine-tune jobs, newest first")
async def list_jobs(services: ServicesDep, _: ReadPrincipal, limit: int = Query(100, ge=1, le=MAX_LIST, description="at most this many")) -> JobList:
    return JobList(jobs=[job_out(j) for j in await services.jobs.list(limit)])


@router.get("/{job_id}", response_model=JobOut, responses=error_responses(404), summary="a fine-tune job")
async def get_job(job_id: str, services: ServicesDep, _: ReadPrincipal) -> JobOut:
    job = await services.jobs.get(job_id)
    if job is None:
        raise HTTPException(404, detail=f"unknown job {job_id!r}")
    return job_out(job)
