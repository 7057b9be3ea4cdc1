"""What the bridge sends to vehicles, from its own MAVLink identity (GCS_SYSID:GCS_COMPID).

Two requests: SET_MESSAGE_INTERVAL for the streams the forecasts need (:data:`REQUESTED_RATES_HZ`,
with ``request_streams``) and REQUEST_MESSAGE(AUTOPILOT_VERSION), which type rules on vendor or
product ids need. SET_MESSAGE_INTERVAL is idempotent, so a round is repeated
(:data:`REQUEST_ROUNDS`, every :data:`REQUEST_RETRY_S`) rather than acknowledged: one lost datagram
must not leave a vehicle at its default rates.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

GCS_SYSID, GCS_COMPID = 254, 190  # the bridge's own MAVLink identity when it asks for streams
# What the bridge asks each vehicle for (msg id -> Hz) when request_streams is on.
REQUESTED_RATES_HZ = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    mavlink.MAVLINK_MSG_ID_WIND_COV: 5.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
}
REQUEST_ROUNDS = 3  # SET_MESSAGE_INTERVAL rounds per vehicle
VERSION_REQUESTS = 5  # REQUEST_MESSAGE(AUTOPILOT_VERSION) at most, until one arrives
REQUEST_RETRY_S = 1.0


class RequestEncoder:
    """Encodes one round of requests to a vehicle as one datagram (its own packet sequence)."""

    def __init__(self) -> None:
        self._gcs = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)

    def encode(self, sysid: int, compid: int, streams: bool, version: bool) -> bytes:
        """SET_MESSAGE_INTERVAL for every stream (``streams``), then REQUEST_MESSAGE(AUTOPILOT_VERSION) (``version``)."""
        gcs = self._gcs
        out = bytearray()
        if streams:
            for msg_id, hz in REQUESTED_RATES_HZ.items():
                cmd = gcs.command_long_encode(sysid, compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)
                out += cmd.pack(gcs)
        if version:
            cmd = gcs.command_long_encode(sysid, compid, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
            out += cmd.pack(gcs)
        return bytes(out)
