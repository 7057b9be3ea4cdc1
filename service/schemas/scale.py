"""What GET /v1/deployment answers: this replica's part in a Redis deployment (or that there is none)."""

from __future__ import annotations

from pydantic import BaseModel, Field


class CellOut(BaseModel):
    cell: str = Field(description="cell:IX:IY, the square [IX, IX+1) x [IY, IY+1) cell sizes east and north of the reference")
    owner: str | None = Field(description="the replica whose lease it is (None: none now)")
    vehicles: int


class WorkOut(BaseModel):
    id: str
    cell: str | None
    owner: str | None = Field(description="the replica whose cycle forecast it last, in the merged picture")
    worked_t_s: float | None = Field(description="when that cycle ran (service clock: wall-clock seconds)")
    forecast: bool = Field(description="the merged picture holds a forecast of it")


class DeploymentOut(BaseModel):
    mode: str = Field(description="single (one process) or redis (replicas)")
    replica_id: str | None = None
    redis: str | None = Field(None, description="up, or down: this replica cannot reach Redis and works alone")
    key_prefix: str | None = None
    cell_size_m: float | None = None
    lease_s: float | None = None
    replicas: list[str] = Field(default_factory=list, description="the replicas heard within two leases")
    cells_owned: list[str] = Field(default_factory=list, description="this replica's")
    mirror: str | None = Field(None, description="scale_mirror: cells (its cells' and their neighbours' streams feed its bridge) or all")
    cells_mirrored: list[str] = Field(default_factory=list, description="the cells whose streams feed its bridge now (with mirror all: every cell's)")
    cells: list[CellOut] = Field(default_factory=list)
    vehicles: list[WorkOut] = Field(default_factory=list)
    counters: dict[str, int] = Field(default_factory=dict)
