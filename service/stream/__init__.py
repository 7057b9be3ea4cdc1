"""The live stream behind ``GET /v1/stream`` (WebSocket): one message per cycle with what changed, for
each client, in the vehicles' states, tracks, declared plans, forecasts and the tracked conflict
alerts of its view.

:mod:`service.stream.frames` turns a cycle (from the local live loop, or any source of the same
shape: :class:`service.stream.hub.StreamCycle`) into a :class:`~service.stream.frames.StreamFrame`
whose pieces (a vehicle's identity, its position at a quantum, its detail) are serialised once, when
a view first needs them. :mod:`service.stream.views` picks a view's share of a frame (a picture) and
builds the message from the picture the client received last; pictures and messages are cached per
distinct view (and picture before), so that clients seeing the same thing share one message.
:mod:`service.stream.hub` holds the clients (a bounded slot each: slow clients cost one frame
reference and their last picture) and hands every frame to all of them; :mod:`service.stream.mirror`
is the reference of how a client applies the messages. What clients send (the query, ``subscribe``
and ``auth`` messages) is parsed in :mod:`service.schemas.stream`; the route is
:mod:`service.routers.stream`.

A client's view: ``vehicles`` (ids or bare system ids; null: all), ``area_enu_m`` (an ENU box; null:
everywhere; a vehicle is in it when its position or a forecast point is), ``m_per_px`` (its map's
metres per pixel; null: no zoom, full precision), ``max_detail`` (default 100: a view holding at most
this many vehicles gets their details) and ``selected`` (up to 16 ids: full detail wherever they are,
within ``vehicles``). The quantum ``q_m`` is the largest power of two metres not above ``m_per_px``:
positions are rounded to it (integers from 1 m up) and the polylines of details at that quantum
(tracks, forecasts with their horizontal half-width, plans) are decimated so that no point left out
is farther than ``q_m`` from what is drawn; times to 0.1 s. Without a zoom (and for the selected
vehicles) details are in full: positions to the mm, half-widths to the cm, times to the ms.

Messages (JSON text; numbers finite, else null):

- ``{"type": "hello", "auth": "off"|"jwt"|"api-key", "period_s", "version", "track_s", "vehicles",
  "area_enu_m", "m_per_px", "max_detail", "selected"}`` (the last five: the view from the query);
- ``{"type": "frame", "seq", "t_s", "skipped", "full", "reference": {"lat_deg", "lon_deg", "alt_m",
  "alt_wgs84_m"} | null, "q_m", "vehicles", "positions", "details", "removed", "details_removed",
  "alerts", "alerts_removed"}``: ``full`` true (a client's first frame): forget everything, this is the
  whole picture; otherwise what changed since the last frame this client was sent (a client that
  skipped frames, ``skipped`` counting them, gets the difference from the last one it got). The lists
  hold what is new or changed: ``vehicles``: ``[k, id, sysid, link_state, state]`` (k: the vehicle's
  key while it stays; a vehicle that goes and comes back gets a new one); ``positions``: ``[k, x, y,
  z, heading_deg]`` (ENU m at the quantum; heading clockwise from north in 10° steps, null when slower
  than 0.3 m/s; x, y, z null without a position); ``details``: ``{"k", "id", "sysid", "vehicle_type",
  "link_state", "mode", "armed", "landed_state", "position_enu_m", "velocity_enu_m_s",
  "setpoint_enu_m", "data_age_s", "state"`` (ok, invalid: its data cannot be forecast; then no
  forecast) ``, "invalid_reason", "conformance"`` (its entry of GET /v1/conformance, or null without
  a declared intent) ``, "position_geo"`` ({lat_deg, lng_deg, alt_amsl_m, alt_wgs84_m} or null)
  ``, "track_enu_m", "track_t_s"`` (service clock; about one point a second over the last TRACK_S,
  oldest first) ``, "plan"`` (``{"t_s", "positions_m"}`` or null) ``, "forecast"`` (``{"model",
  "t_s", "positions_m", "half_width_m", "level"}`` or null) ``}``; ``alerts``: ``{"id", "a", "b",
  "level"`` (advisory, caution, warning) ``, "t_first_loss_s", "t_last_loss_s", "time_to_loss_s",
  "t_cpa_s", "h_dist_cpa_m", "v_dist_cpa_m", "h_sep_m", "v_sep_m"}`` (id ``"a|b"``), or for a
  vehicle not conforming to its intent ``{"id": "conformance|<vehicle>", "kind": "conformance",
  "vehicle", "level"`` (caution: predicted, warning: outside now) and its conformance entry ``}``; an
  alert is in a view when one of its vehicles is. ``removed``: keys of vehicles gone from the view
  (their positions and details with them); ``details_removed``: keys of vehicles still shown without
  their details now; ``alerts_removed``: alert ids;
- ``{"type": "subscribed", "vehicles", "area_enu_m", "m_per_px", "max_detail", "selected"}``: the view
  now in force, after a subscribe;
- ``{"type": "error", "message"}``: a client message was refused (the message names the field).
"""
