"""What a client of the live stream holds, rebuilt from the messages it receives: the reference of how
a client applies ``frame`` messages (a full one, then what changed; format in :mod:`service.stream`).
The web view (service/web/app.js) does the same in JavaScript; the tests and ``trajcast bench
stream`` use this one to check that a client converges to the picture a fresh client gets."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class StreamMirror:
    """A client's picture: its vehicles by key (``id``, ``sysid``, ``link_state``, ``state``,
    ``position_enu_m``, ``heading_deg``, ``detail``: the vehicle's detail or None) and its alerts by id."""

    seq: int | None = None
    t_s: float | None = None
    q_m: float | None = None
    reference: dict[str, Any] | None = None
    vehicles: dict[int, dict[str, Any]] = field(default_factory=dict)
    alerts: dict[str, dict[str, Any]] = field(default_factory=dict)

    def apply(self, msg: dict[str, Any]) -> None:
        """Apply a ``frame`` message (other types are left alone)."""
        if msg.get("type") != "frame":
            return
        if msg["full"]:
            self.vehicles.clear()
            self.alerts.clear()
        self.seq, self.t_s, self.q_m, self.reference = msg["seq"], msg["t_s"], msg["q_m"], msg["reference"]
        for k in msg["removed"]:
            self.vehicles.pop(k, None)
        for k, uid, sysid, link_state, state in msg["vehicles"]:
            v = self.vehicles.setdefault(k, {"position_enu_m": None, "heading_deg": None, "detail": None})
            v.update(id=uid, sysid=sysid, link_state=link_state, state=state)
        for k, x, y, z, heading in msg["positions"]:
            v = self.vehicles[k]
            v["position_enu_m"] = None if x is None else [x, y, z]
            v["heading_deg"] = heading
        for k in msg["details_removed"]:
            self.vehicles[k]["detail"] = None
        for d in msg["details"]:
            self.vehicles[d["k"]]["detail"] = d
        for aid in msg["alerts_removed"]:
            self.alerts.pop(aid, None)
        for a in msg["alerts"]:
            self.alerts[a["id"]] = a

    def by_id(self) -> dict[str, dict[str, Any]]:
        """The vehicles by id."""
        return {v["id"]: v for v in self.vehicles.values()}

    def state(self) -> tuple[dict[int, dict[str, Any]], dict[str, dict[str, Any]]]:
        """Everything it holds (to compare two clients' pictures)."""
        return self.vehicles, self.alerts
