"""Every Redis key of a deployment, in one place: each starts with the configured prefix, and each
carries a hash tag (the part in braces) so that in a Redis Cluster a cell's stream, lease and result
stay on one shard and the deployment-wide keys on another.

``PREFIX:{cell:IX:IY}:in``      the cell's stream of accepted MAVLink frames (Redis Stream)
``PREFIX:{cell:IX:IY}:lease``   which replica owns the cell (string, expires)
``PREFIX:{cell:IX:IY}:result``  the owner's latest cycle result for the cell (string, expires)
``PREFIX:{lobby}:in``           frames of vehicles not yet placed in a cell (Redis Stream)
``PREFIX:{g}:cells``            the cells whose streams exist (set)
``PREFIX:{g}:cell-of``          vehicle id -> the cell that owns its work (hash)
``PREFIX:{g}:replicas``         replica id -> last heartbeat, wall clock (sorted set)
``PREFIX:{g}:plans``            vehicle id -> its declared plan (hash; each plan carries its end time)
``PREFIX:{g}:intents``          vehicle id -> its declared operational intent (hash)
``PREFIX:{g}:events``           pub/sub channel: plans, intents, activations, cycles
"""

from __future__ import annotations

from dataclasses import dataclass

from service.scale.cells import Cell


@dataclass(frozen=True)
class Keys:
    prefix: str

    def cell_stream(self, cell: Cell) -> str:
        return f"{self.prefix}:{{{cell.tag}}}:in"

    def cell_lease(self, cell: Cell) -> str:
        return f"{self.prefix}:{{{cell.tag}}}:lease"

    def cell_result(self, cell: Cell) -> str:
        return f"{self.prefix}:{{{cell.tag}}}:result"

    @property
    def lobby_stream(self) -> str:
        return f"{self.prefix}:{{lobby}}:in"

    def stream(self, cell: Cell | None) -> str:
        """The stream of a cell's frames (None: the lobby's)."""
        return self.lobby_stream if cell is None else self.cell_stream(cell)

    @property
    def cells(self) -> str:
        return f"{self.prefix}:{{g}}:cells"

    @property
    def cell_of(self) -> str:
        return f"{self.prefix}:{{g}}:cell-of"

    @property
    def replicas(self) -> str:
        return f"{self.prefix}:{{g}}:replicas"

    @property
    def plans(self) -> str:
        return f"{self.prefix}:{{g}}:plans"

    @property
    def intents(self) -> str:
        return f"{self.prefix}:{{g}}:intents"

    @property
    def events(self) -> str:
        return f"{self.prefix}:{{g}}:events"
