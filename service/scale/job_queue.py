"""The fine-tune job queue of a Redis deployment: one Redis Stream (``PREFIX:{jobs}:queue``) worked
through one consumer group (``workers``), each replica a consumer of its own.

- A job is queued as an entry ``job=ID before=K`` (K: the runs it had before this entry; 0 when new).
- A worker takes a new entry with XREADGROUP (blocking, so a queued job starts at once) or, first, an
  entry another consumer took and left idle for longer than the lease (XAUTOCLAIM): its replica died
  while it ran the job. The entry's delivery count plus K is the run's attempt number.
- While the job runs, its worker claims the entry anew every third of the lease (XCLAIM JUSTID,
  which only resets its idle time), after checking that it is still its own.
- Done: XACK and XDEL. Handed back (a clean shutdown): XACK, XDEL and a new entry with K = this
  attempt, which the next free worker takes at once.

Every key has the ``{jobs}`` hash tag, so the queue works on a Redis Cluster as on one Redis.
Nothing read from the stream runs as code: an entry is two fields of text, checked.
"""

from __future__ import annotations

import contextlib
import logging
import re
from dataclasses import dataclass

from redis.exceptions import ResponseError

from service.scale.config import ScaleConfig
from service.scale.connection import Client
from service.scale.keys import Keys

log = logging.getLogger(__name__)

GROUP = "workers"
MAX_QUEUED = 100_000  # entries the stream keeps (approximately): far more jobs than a deployment queues
_JOB_ID = re.compile(r"[0-9a-f]{12}")


@dataclass(frozen=True)
class Taken:
    entry_id: bytes
    job_id: str
    attempt: int  # 1 for a job's first run
    before: int  # the runs counted before this entry


class JobQueue:
    def __init__(self, client: Client, keys: Keys, cfg: ScaleConfig, lease_s: float) -> None:
        self.client = client
        self.stream = keys.job_queue
        self.me = cfg.replica_id
        self.lease_ms = int(lease_s * 1000)
        self.block_ms = max(10, int(min(1.0, cfg.timeout_s / 2) * 1000))  # within the client's socket timeout
        self._group_made = False

    async def ensure_group(self) -> None:
        """The consumer group, made with the stream if need be (again after Redis lost them)."""
        if self._group_made:
            return
        with contextlib.suppress(ResponseError):  # BUSYGROUP: it exists
            await self.client.xgroup_create(self.stream, GROUP, id="0", mkstream=True)
        self._group_made = True

    def lost(self) -> None:
        """Redis failed: the group is made again (if need be) before the next read."""
        self._group_made = False

    async def put(self, job_id: str, before: int = 0) -> bytes:
        """Queue a job (``before``: the runs it already had)."""
        entry_id: bytes = await self.client.xadd(self.stream, {"job": job_id, "before": str(before)}, maxlen=MAX_QUEUED, approximate=True)
        return entry_id

    async def take(self) -> Taken | None:
        """A dead worker's job (idle longer than the lease), else a new one (waiting up to block_ms);
        None when there is none. An entry that is not a job is acknowledged and dropped."""
        try:
            reclaimed = await self.client.xautoclaim(self.stream, GROUP, self.me, min_idle_time=self.lease_ms, start_id="0-0", count=1)
            entries = reclaimed[1] if reclaimed else []
            if not entries:
                got = await self.client.xreadgroup(GROUP, self.me, {self.stream: ">"}, count=1, block=self.block_ms)
                entries = got[0][1] if got else []
        except ResponseError as err:
            if "NOGROUP" in str(err):  # Redis lost the stream (a restart): made again on the next call
                self.lost()
                return None
            raise
        if not entries:
            return None
        entry_id, fields = entries[0]
        job_id, before = _fields(fields or {})
        if job_id is None:
            log.warning("fine-tune queue: entry %r is not a job, dropped", entry_id)
            await self.done(entry_id)
            return None
        pending = await self.client.xpending_range(self.stream, GROUP, min=entry_id, max=entry_id, count=1)
        delivered = int(pending[0]["times_delivered"]) if pending else 1
        return Taken(entry_id, job_id, before + delivered, before)

    async def renew(self, entry_id: bytes) -> bool:
        """Keep a running job's entry this worker's: False when it is not any more (another worker
        reclaimed it, or it is gone)."""
        pending = await self.client.xpending_range(self.stream, GROUP, min=entry_id, max=entry_id, count=1)
        if not pending or _text(pending[0]["consumer"]) != self.me:
            return False
        claimed = await self.client.xclaim(self.stream, GROUP, self.me, min_idle_time=0, message_ids=[entry_id], justid=True)
        return bool(claimed)

    async def done(self, entry_id: bytes) -> None:
        """The entry's job needs no more runs (finished, or failed for good)."""
        pipe = self.client.pipeline(transaction=False)
        pipe.xack(self.stream, GROUP, entry_id)
        pipe.xdel(self.stream, entry_id)
        await pipe.execute()

    async def hand_back(self, taken: Taken) -> None:
        """This worker stops (shutdown): the job queued again at once, its runs so far counted."""
        await self.done(taken.entry_id)
        await self.put(taken.job_id, taken.attempt)


def _text(x: object) -> str:
    return x.decode() if isinstance(x, bytes) else str(x)


def _fields(fields: dict[bytes, bytes]) -> tuple[str | None, int]:
    """(job id, runs before) of an entry; (None, 0) when it is not a job."""
    job, before = fields.get(b"job", b""), fields.get(b"before", b"0")
    try:
        job_id, k = job.decode(), int(before)
    except (UnicodeDecodeError, ValueError):
        return None, 0
    if not _JOB_ID.fullmatch(job_id) or not 0 <= k < 1000:
        return None, 0
    return job_id, k
