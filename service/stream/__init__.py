"""The live stream behind ``GET /v1/stream`` (WebSocket): one message per live cycle with the vehicles'
states, recent tracks, declared plans, forecasts and the tracked conflict alerts, filtered per client.

:mod:`service.stream.frames` turns a cycle into a :class:`~service.stream.frames.StreamFrame`: every
vehicle and every alert serialised to JSON once, a client's message the pieces that pass its filter,
cached per distinct filter, so that a hundred clients cost one serialisation, not a hundred.
:mod:`service.stream.hub` holds the clients (a bounded slot each: slow clients cost one frame
reference) and hands every frame to all of them. What clients send (the query, ``subscribe`` and
``auth`` messages) is parsed in :mod:`service.schemas.stream`; the route (accept, authentication, the
send and receive loops) is :mod:`service.routers.stream`.

Messages (JSON text; numbers finite, else null; positions to the mm, half-widths to the cm, times to the ms):

- ``{"type": "hello", "auth": "off"|"jwt"|"api-key", "period_s", "version", "track_s", "vehicles", "area_enu_m"}``
  (the last two: the filter from the query);
- ``{"type": "snapshot", "seq", "t_s", "skipped", "reference": {"lat_deg", "lon_deg", "alt_m"} | null,
  "vehicles": [...], "alerts": [...]}``; a vehicle: ``id, sysid, vehicle_type, link_state, mode, armed,
  landed_state, position_enu_m, velocity_enu_m_s, setpoint_enu_m, data_age_s, state`` (ok, invalid: its data cannot be
  forecast; then no forecast) ``, invalid_reason, track_enu_m`` and its times ``track_t_s`` (service clock; about one
  point a second over the last TRACK_S, oldest first), ``plan`` (``{"t_s", "positions_m"}`` or null),
  ``forecast`` (``{"model", "t_s", "positions_m", "half_width_m", "level"}`` or null), ``conformance`` (its
  entry of GET /v1/conformance, or null without a declared intent); an alert: ``a, b,
  level`` (advisory, caution, warning) ``, t_first_loss_s, t_last_loss_s, time_to_loss_s, t_cpa_s,
  h_dist_cpa_m, v_dist_cpa_m, h_sep_m, v_sep_m``, or for a vehicle not conforming to its intent
  ``kind: "conformance", vehicle, level`` (caution: predicted, warning: outside now) and its conformance entry;
- ``{"type": "subscribed", "vehicles", "area_enu_m"}``: the filter now in force, after a subscribe;
- ``{"type": "error", "message"}``: a client message was refused (the message names the field).
"""
