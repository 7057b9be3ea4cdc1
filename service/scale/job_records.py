"""Fine-tune job records in Redis, seen alike by every replica: ``PREFIX:{jobs}:records`` (a hash of
job id -> JSON) and ``PREFIX:{jobs}:by-created`` (the ids by creation time, for the newest-first
list). Beyond :data:`service.jobs.MAX_JOBS_KEPT` jobs the oldest finished ones are forgotten.

A record is the :class:`~service.finetune_run.Job`'s fields plus the replica that runs it and the
attempt. What is read back is checked field by field: a record that is not one (another program's
value under the prefix) is skipped and logged, never served.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, fields
from typing import Any

from service.finetune_run import FINISHED, Job, JobState
from service.jobs import MAX_JOBS_KEPT
from service.scale.connection import REDIS_ERRORS, Client, RedisUnavailableError
from service.scale.keys import Keys

log = logging.getLogger(__name__)

_OPTIONAL_TEXT = ("message", "result", "gate")
_OPTIONAL_TIMES = ("started_s", "finished_s")


def dump_record(job: Job, replica: str | None = None, attempt: int = 0) -> str:
    return json.dumps({**asdict(job), "state": job.state.value, "replica": replica, "attempt": attempt}, allow_nan=False)


def _number(v: object) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"not a finite number: {v!r}")
    return float(v)


def load_record(raw: bytes | str) -> Job:
    """The job of a record; ValueError (or KeyError, TypeError) for anything else."""
    obj: dict[str, Any] = json.loads(raw)
    if not isinstance(obj, dict):
        raise ValueError("not a JSON object")
    values: dict[str, Any] = {}
    for f in fields(Job):
        v = obj[f.name]
        if f.name == "state":
            v = JobState(v)
        elif f.name == "activate":
            if not isinstance(v, bool):
                raise ValueError("activate is not a boolean")
        elif f.name in ("progress", "created_s"):
            v = _number(v)
        elif f.name in _OPTIONAL_TIMES:
            v = None if v is None else _number(v)
        elif f.name in _OPTIONAL_TEXT:
            if v is not None and not isinstance(v, str):
                raise ValueError(f"{f.name} is not text")
        elif not isinstance(v, str):
            raise ValueError(f"{f.name} is not text")
        values[f.name] = v
    return Job(**values)


def _text(v: bytes | str) -> str:
    return v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)


def _forgettable(raw: bytes | str) -> bool:
    """A finished job's record, or no record at all."""
    try:
        return load_record(raw).state in FINISHED
    except (ValueError, KeyError, TypeError):
        return True


def _unavailable(err: Exception) -> RedisUnavailableError:
    return RedisUnavailableError(f"fine-tune job records: Redis failed: {err}")


class RedisJobRecords:
    """The records of one deployment (``keys``' prefix). Every method raises
    :class:`RedisUnavailableError` (503) when Redis fails."""

    def __init__(self, client: Client, keys: Keys) -> None:
        self.client = client
        self.keys = keys

    async def add(self, job: Job, replica: str | None = None) -> None:
        try:
            pipe = self.client.pipeline(transaction=False)
            pipe.hset(self.keys.job_records, job.id, dump_record(job, replica))
            pipe.zadd(self.keys.jobs_by_created, {job.id: job.created_s})
            pipe.zcard(self.keys.jobs_by_created)
            _, _, n = await pipe.execute()
            if n > MAX_JOBS_KEPT:
                await self._prune()
        except REDIS_ERRORS as err:
            raise _unavailable(err) from err

    async def _prune(self) -> None:
        old = [_text(i) for i in await self.client.zrevrange(self.keys.jobs_by_created, MAX_JOBS_KEPT, -1)]
        if not old:
            return
        raws = await self.client.hmget(self.keys.job_records, old)
        gone = [jid for jid, raw in zip(old, raws, strict=True) if raw is None or _forgettable(raw)]
        if gone:
            pipe = self.client.pipeline(transaction=False)
            pipe.hdel(self.keys.job_records, *gone)
            pipe.zrem(self.keys.jobs_by_created, *gone)
            await pipe.execute()

    @staticmethod
    def _parse(job_id: str, raw: bytes | str) -> Job | None:
        try:
            return load_record(raw)
        except (ValueError, KeyError, TypeError) as err:
            log.warning("fine-tune job record %r in Redis is not one (%s): skipped", job_id[:40], err)
            return None

    async def put(self, job: Job, replica: str | None, attempt: int) -> None:
        try:
            await self.client.hset(self.keys.job_records, job.id, dump_record(job, replica, attempt))
        except REDIS_ERRORS as err:
            raise _unavailable(err) from err

    async def get(self, job_id: str) -> Job | None:
        try:
            raw = await self.client.hget(self.keys.job_records, job_id)
        except REDIS_ERRORS as err:
            raise _unavailable(err) from err
        return None if raw is None else self._parse(job_id, raw)

    async def list(self, limit: int = 100) -> list[Job]:
        """The newest ``limit`` jobs, newest first."""
        try:
            ids = await self.client.zrevrange(self.keys.jobs_by_created, 0, max(int(limit), 1) - 1)
            raws = await self.client.hmget(self.keys.job_records, ids) if ids else []
        except REDIS_ERRORS as err:
            raise _unavailable(err) from err
        jobs = [self._parse(_text(i), raw) for i, raw in zip(ids, raws, strict=True) if raw is not None]
        return [j for j in jobs if j is not None]

    async def counts(self) -> dict[str, int]:
        out = {s.value: 0 for s in JobState}
        try:
            raws = await self.client.hvals(self.keys.job_records)
        except REDIS_ERRORS as err:
            raise _unavailable(err) from err
        for raw in raws:
            job = self._parse("?", raw)
            if job is not None:
                out[job.state.value] += 1
        return out
