"""The replica's part in a Redis deployment (docs/scale.md): which cells it and the others own, who
forecast each vehicle last; in one process, just that."""

from __future__ import annotations

import dataclasses

from fastapi import APIRouter

from service.deps import ReadPrincipal, ServicesDep
from service.schemas.responses import AUTH_ERRORS, error_responses
from service.schemas.scale import CellOut, DeploymentOut, WorkOut

router = APIRouter(prefix="/v1/deployment", tags=["deployment"], responses=error_responses(*AUTH_ERRORS))


@router.get("", response_model=DeploymentOut, responses=error_responses(503), summary="this replica, the cells' owners, who forecast each vehicle")
async def get_deployment(services: ServicesDep, _: ReadPrincipal) -> DeploymentOut:
    node = services.scale
    if node is None:
        return DeploymentOut(mode="single")
    owners = await node.lease_owners()  # 503 (Retry-After) when Redis cannot say
    st = node.status
    forecasts = services.last_cycle.snapshot.forecasts
    counts: dict[str, int] = {}
    for cell in node.cell_map.values():
        counts[cell.tag] = counts.get(cell.tag, 0) + 1
    counters = {k: int(v) for k, v in dataclasses.asdict(node.counters).items()}
    counters |= {f"leases_{k}": int(v) for k, v in dataclasses.asdict(node.leases.counters).items()}
    counters |= {f"results_{k}": int(v) for k, v in dataclasses.asdict(node.feed.counters).items()}
    counters |= {"cycles": st.cycles, "alone_cycles": st.alone_cycles, "redis_errors": st.redis_errors, "duplicates_dropped": node.dedup.dropped}
    counters["cycle_redis_ms"] = round(1000.0 * st.cycle_redis_total_s)  # the Redis parts of its cycles so far
    return DeploymentOut(
        mode="redis",
        replica_id=node.cfg.replica_id,
        redis=st.link.value,
        key_prefix=node.cfg.key_prefix,
        cell_size_m=node.cfg.cell_size_m,
        lease_s=node.cfg.lease_s,
        replicas=node.leases.replicas,
        cells_owned=sorted(c.tag for c in node.leases.owned),
        mirror=node.cfg.mirror.value,
        cells_mirrored=sorted(c.tag for c in node.cells_mirrored()),
        cells=[CellOut(cell=c.tag, owner=o, vehicles=counts.get(c.tag, 0)) for c, o in owners.items()],
        vehicles=[
            WorkOut(
                id=uid,
                cell=cell.tag if (cell := node.cell_map.get(uid)) else None,
                owner=st.owner_of.get(uid),
                worked_t_s=st.worked_t_s.get(uid),
                forecast=uid in forecasts,
            )
            for uid in sorted(set(node.cell_map) | set(st.owner_of))
        ],
        counters=counters,
    )
