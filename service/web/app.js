// trajcast live view: a plain script (no framework, no build step). It reads the service's
// WebSocket stream (/v1/stream), draws a top-down map in the local ENU frame (x east, y north,
// metres) and, for the selected vehicle, its altitude against time.
//
// The page's own URL: ?access_token=<jwt> or ?api_key=<key> are passed on to the stream's query;
// #access_token=... or #api_key=... (a fragment: never sent to the server, so never in its logs)
// are sent as the stream's first message instead. ?vehicles=1,2 and ?area=x_min,y_min,x_max,y_max
// are passed on as the stream's filter; ?select=<vehicle id> selects a vehicle from the start.
//
// The stream sends a full frame first, then what changed (service/stream/__init__.py has the
// format): the page keeps its picture (vehicles by key, alerts by id) and applies each frame. It
// tells the stream what it shows: the map's area (with a margin; none while it fits the view to the
// vehicles) and metres per pixel whenever the map pans or zooms, and the selected vehicle, which
// alone gets its full detail. Many vehicles are drawn as dots; tracks, forecasts and labels only for
// those the stream gave details (a view with few vehicles, and the selected one).
"use strict";

(() => {
  const GEO_MIN_INTERVAL_MS = 150; // the pointer's WGS-84 read-out asks the service at most this often
  const LEVEL_COLOUR = { advisory: "#d4b000", caution: "#ff8c00", warning: "#e0201b" };
  const LEVEL_RANK = { advisory: 1, caution: 2, warning: 3 };
  const PALETTE = ["#3b6fd8", "#16a394", "#9b4dca", "#c2572b", "#2a8f2a", "#c23b7a", "#4a5a7a", "#8a7a1a"];
  const BACKOFF_MIN_MS = 500;
  const BACKOFF_MAX_MS = 10000;
  const CLOSE_POLICY = 1008; // the service closes with this when authentication fails
  const HISTORY_KEEP_S = 180; // altitude history kept per vehicle, seconds of service clock
  const TUBE_SUBSTEPS = 4; // ellipses drawn between two forecast points, so that the band is continuous
  const PICK_RADIUS_PX = 16;
  const TRACK_STEP_S = 1.0; // the stream's nominal spacing of track points
  const VIEW_SEND_MS = 250; // the map's view is sent to the stream at most this often
  const VIEW_MARGIN = 0.5; // the area asked for: the visible one, widened by this share of its size each side
  const MAX_LISTED = 200; // vehicles in the side list at most (the selected first, then those with details)
  const MAX_ALERTS_LISTED = 100;
  const LABELS_UP_TO = 300; // vehicles drawn with their name and altitude when no more are shown

  const $ = (id) => document.getElementById(id);
  const el = {
    status: $("status"), map: $("map"), alt: $("altitude"), vehicles: $("vehicles"), alerts: $("alerts"),
    selected: $("selected"), selectedInfo: $("selected-info"), latlon: $("latlon"), fit: $("fit"),
    alertCount: $("alert-count"), vehicleCount: $("vehicle-count"), noAlerts: $("no-alerts"), noVehicles: $("no-vehicles"),
  };
  const query = new URLSearchParams(window.location.search);
  const fragment = new URLSearchParams(window.location.hash.replace(/^#/, ""));
  const firstMessageToken = fragment.get("access_token") || fragment.get("api_key") || null;

  const state = {
    socket: null,
    phase: "connecting", // connecting | connected | disconnected | auth-failed | refused (a bad filter)
    attempts: 0,
    retryAt: 0,
    authMode: null,
    periodS: 1.0,
    version: null,
    seq: null,
    tS: null,
    skipped: 0,
    receivedAt: 0, // performance.now() of the last snapshot
    reference: null,
    vehicles: new Map(), // key -> {k, id, sysid, link_state, state, pos, heading, detail}
    byId: new Map(), // id -> key
    alerts: new Map(), // alert id -> alert
    sortedAlerts: [],
    history: new Map(), // id -> [[t_s, z_m], ...] as seen by this page (vehicles with details)
    selected: query.get("select"),
    message: "",
    bytes: 0, // characters of the stream's messages received since the page loaded (ASCII JSON: bytes)
    frames: 0,
    sentView: "",
  };

  const view = { cx: 0, cy: 0, scale: 1, auto: true, w: 0, h: 0, dpr: 1, fitted: false };
  const pointer = { x: null, y: null, down: null, moved: false };
  let drawPending = false;

  // ------------------------------------------------------------------------------------------- stream

  function streamUrl() {
    const url = new URL("v1/stream", window.location.href);
    url.protocol = window.location.protocol === "https:" ? "wss:" : "ws:";
    url.hash = "";
    url.search = "";
    if (state.selected) url.searchParams.set("selected", state.selected);
    for (const name of ["access_token", "api_key", "vehicles", "area"]) {
      const value = query.get(name);
      if (value) url.searchParams.set(name, value);
    }
    return url.toString();
  }

  function connect() {
    state.phase = "connecting";
    updateStatus();
    let socket;
    try {
      socket = new WebSocket(streamUrl());
    } catch (err) {
      state.message = `cannot open the stream: ${err.message}`;
      scheduleReconnect();
      return;
    }
    state.socket = socket;
    socket.addEventListener("open", () => {
      if (firstMessageToken) socket.send(JSON.stringify({ type: "auth", token: firstMessageToken }));
      state.message = "";
      updateStatus();
    });
    socket.addEventListener("message", (event) => {
      state.bytes += typeof event.data === "string" ? event.data.length : 0;
      let msg;
      try {
        msg = JSON.parse(event.data);
      } catch (err) {
        console.warn("trajcast: a stream message that is not JSON was ignored", err);
        return;
      }
      onMessage(msg);
    });
    socket.addEventListener("close", (event) => {
      if (state.socket !== socket) return;
      state.socket = null;
      if (event.code === CLOSE_POLICY) {
        // the same code refuses a bad filter in the page's URL; its reason starts with the parameter's name
        state.phase = /^(vehicles|area|selected|m_per_px|max_detail)\b/.test(event.reason || "") ? "refused" : "auth-failed";
        state.message = event.reason || "the service refused the credentials";
        updateStatus();
        return; // retrying would fail the same way
      }
      state.message = event.reason ? `closed (${event.code}): ${event.reason}` : `closed (code ${event.code})`;
      scheduleReconnect();
    });
    // an "error" event is always followed by "close", which reconnects
  }

  function scheduleReconnect() {
    state.phase = "disconnected";
    const delay = Math.min(BACKOFF_MAX_MS, BACKOFF_MIN_MS * 2 ** state.attempts);
    state.attempts += 1;
    state.retryAt = performance.now() + delay;
    updateStatus();
    window.setTimeout(connect, delay);
  }

  function onMessage(msg) {
    switch (msg.type) {
      case "hello":
        state.phase = "connected";
        state.attempts = 0;
        state.authMode = msg.auth;
        state.periodS = Number(msg.period_s) > 0 ? Number(msg.period_s) : 1.0;
        state.version = msg.version || null;
        state.sentView = "";
        sendView();
        updateStatus();
        break;
      case "frame":
        state.phase = "connected";
        onFrame(msg);
        break;
      case "error":
        state.message = `service: ${msg.message}`;
        updateStatus();
        break;
      default:
        break; // newer servers may send more kinds; this page ignores them
    }
  }

  function colourOf(v) {
    return PALETTE[v.k % PALETTE.length];
  }

  function vehicleOf(id) {
    const k = state.byId.get(String(id));
    return k === undefined ? null : state.vehicles.get(k);
  }

  function applyFrame(msg) {
    if (msg.full) { state.vehicles.clear(); state.byId.clear(); state.alerts.clear(); }
    for (const k of msg.removed) {
      const v = state.vehicles.get(k);
      if (v) { state.byId.delete(v.id); state.history.delete(v.id); state.vehicles.delete(k); }
    }
    for (const [k, id, sysid, linkState, vstate] of msg.vehicles) {
      let v = state.vehicles.get(k);
      if (!v) { v = { k, pos: null, heading: null, detail: null }; state.vehicles.set(k, v); }
      Object.assign(v, { id: String(id), sysid, link_state: linkState, state: vstate });
      state.byId.set(v.id, k);
    }
    for (const [k, x, y, z, heading] of msg.positions) {
      const v = state.vehicles.get(k);
      if (v) { v.pos = x === null ? null : [x, y, z]; v.heading = heading; }
    }
    for (const k of msg.details_removed) {
      const v = state.vehicles.get(k);
      if (v) { v.detail = null; state.history.delete(v.id); }
    }
    for (const d of msg.details) {
      const v = state.vehicles.get(d.k);
      if (v) v.detail = d;
    }
    for (const id of msg.alerts_removed) state.alerts.delete(id);
    for (const a of msg.alerts) state.alerts.set(a.id, a);
  }

  function onFrame(msg) {
    state.seq = msg.seq;
    state.tS = msg.t_s;
    state.skipped = msg.skipped || 0;
    state.reference = msg.reference || null;
    state.receivedAt = performance.now();
    state.frames += 1;
    applyFrame(msg);
    for (const v of state.vehicles.values()) {
      const d = v.detail;
      if (!d || !d.position_enu_m) continue;
      const t = msg.t_s - (Number(d.data_age_s) || 0);
      const h = state.history.get(v.id) || [];
      if (!h.length || t > h[h.length - 1][0] + 1e-6) h.push([t, d.position_enu_m[2]]);
      while (h.length && h[0][0] < msg.t_s - HISTORY_KEEP_S) h.shift();
      state.history.set(v.id, h);
    }
    state.sortedAlerts = [...state.alerts.values()].sort(
      (p, q) => (LEVEL_RANK[q.level] || 0) - (LEVEL_RANK[p.level] || 0) || ttl(p) - ttl(q));
    if (view.auto) fitView();
    renderVehicles();
    renderAlerts();
    updateStatus();
    requestDraw();
  }

  // what the map shows, for the stream: its area (none while fitting the view to the vehicles) and its
  // metres per pixel; and the selected vehicle. Sent when it changed, at most every VIEW_SEND_MS.
  let viewTimer = null;
  function sendView() {
    if (viewTimer !== null) return;
    viewTimer = window.setTimeout(() => {
      viewTimer = null;
      const socket = state.socket;
      if (!socket || socket.readyState !== WebSocket.OPEN || state.phase !== "connected" || view.w < 10) return;
      // metres per pixel rounded down to a power of two (what the stream's quantum takes from it), and
      // the area on a grid of half the view's size: the view is sent again only when that changes
      const mPerPx = 2 ** Math.floor(Math.log2(1 / view.scale));
      const msg = { type: "subscribe", m_per_px: Math.min(1e5, Math.max(1e-3, mPerPx)), selected: state.selected ? [state.selected] : [] };
      if (!query.get("area")) {
        if (view.auto) {
          msg.area_enu_m = null;
        } else {
          const [x0, y1] = toWorld(0, 0), [x1, y0] = toWorld(view.w, view.h);
          const mx = (x1 - x0) * VIEW_MARGIN, my = (y1 - y0) * VIEW_MARGIN;
          const g = niceStep(Math.max(x1 - x0, y1 - y0) / 2);
          msg.area_enu_m = [Math.floor((x0 - mx) / g) * g, Math.floor((y0 - my) / g) * g, Math.ceil((x1 + mx) / g) * g, Math.ceil((y1 + my) / g) * g];
        }
      }
      const text = JSON.stringify(msg);
      if (text === state.sentView) return;
      state.sentView = text;
      socket.send(text);
    }, VIEW_SEND_MS);
  }

  function ttl(alert) {
    return alert.time_to_loss_s === null || alert.time_to_loss_s === undefined ? Infinity : alert.time_to_loss_s;
  }

  // --------------------------------------------------------------------------------------- side panel

  function updateStatus() {
    const parts = [];
    let phase = state.phase;
    if (phase === "connected" && state.receivedAt && performance.now() - state.receivedAt > 3000 * Math.max(1, state.periodS)) {
      phase = "stale";
    }
    if (phase === "auth-failed") {
      parts.push(`authentication failed: ${state.message}. Open this page with #access_token=<token> or #api_key=<key> (or ?… in the query).`);
    } else if (phase === "refused") {
      parts.push(`the stream refused this page's URL: ${state.message}`);
    } else {
      parts.push({ connecting: "connecting…", connected: "connected", stale: "connected, no snapshot lately", disconnected: "disconnected" }[phase]);
      if (phase === "disconnected") parts.push(`retry in ${Math.max(0, (state.retryAt - performance.now()) / 1000).toFixed(1)} s`);
      if (state.authMode) parts.push(`auth ${state.authMode}`);
      if (state.seq !== null) parts.push(`seq ${state.seq}`);
      if (state.skipped) parts.push(`${state.skipped} skipped`);
      if (state.message && phase !== "connected") parts.push(state.message);
    }
    el.status.textContent = parts.join(" · ");
    el.status.dataset.state = phase;
    el.status.dataset.seq = state.seq === null ? "" : String(state.seq);
    el.status.dataset.auth = state.authMode || "";
  }

  function shortName(v) {
    return `#${v.sysid}`;
  }

  function worstAlerts() {
    const worst = new Map(); // vehicle id -> its worst alert
    for (const a of state.alerts.values()) {
      for (const id of a.kind === "conformance" ? [a.vehicle] : [a.a, a.b]) {
        const w = worst.get(String(id));
        if (!w || (LEVEL_RANK[a.level] || 0) > (LEVEL_RANK[w.level] || 0)) worst.set(String(id), a);
      }
    }
    return worst;
  }

  function child(parent, tag, cls, text) {
    const node = document.createElement(tag);
    if (cls) node.className = cls;
    if (text !== undefined) node.textContent = text;
    parent.appendChild(node);
    return node;
  }

  function fmt(x, digits = 1) {
    return x === null || x === undefined || !Number.isFinite(Number(x)) ? "–" : Number(x).toFixed(digits);
  }

  // the side list: the vehicles the stream gave details (a view with few vehicles; the selected one),
  // at most MAX_LISTED; the others are dots on the map
  function renderVehicles() {
    const listed = [...state.vehicles.values()].filter((v) => v.detail).sort((p, q) =>
      (q.id === state.selected) - (p.id === state.selected) || p.sysid - q.sysid || (p.id < q.id ? -1 : 1)).slice(0, MAX_LISTED);
    listed.sort((p, q) => p.sysid - q.sysid || (p.id < q.id ? -1 : 1));
    const existing = new Map([...el.vehicles.children].map((li) => [li.dataset.vehicleId, li]));
    const worstOf = worstAlerts();
    listed.forEach((vehicle, index) => {
      const id = vehicle.id, v = vehicle.detail;
      let li = existing.get(id);
      if (!li) {
        li = document.createElement("li");
        li.dataset.vehicleId = id;
        li.addEventListener("click", () => select(id));
      }
      existing.delete(id);
      li.replaceChildren();
      const swatch = child(li, "span", "swatch");
      swatch.style.background = colourOf(vehicle);
      const name = child(li, "span", "name", shortName(v));
      child(name, "span", "type", ` ${v.vehicle_type}`).style.fontWeight = "400";
      const worst = worstOf.get(id);
      if (worst) child(name, "span", `badge ${worst.level}`, worst.level);
      child(li, "span", "alt", v.position_enu_m ? `z ${fmt(v.position_enu_m[2])} m` : "no position");
      if (v.position_geo) {
        const g = v.position_geo;
        const alt = g.alt_wgs84_m !== null ? `${fmt(g.alt_wgs84_m, 1)} m WGS-84` : `${fmt(g.alt_amsl_m, 1)} m AMSL`;
        child(li, "span", "geo", `${latLonText(g.lat_deg, g.lng_deg)} · ${alt}`);
        li.dataset.lat = String(g.lat_deg);
        li.dataset.lon = String(g.lng_deg);
      }
      const age = Number(v.data_age_s);
      const conf = v.conformance ? ` · ${v.conformance.state.replace(/_/g, " ")}` : "";
      child(li, "span", "sub", `${v.mode}${v.armed ? " · armed" : ""} · ${v.link_state}${conf} · age ${fmt(age)} s · ${id}`);
      li.dataset.conformance = v.conformance ? v.conformance.state : "";
      li.classList.toggle("selected", id === state.selected);
      li.classList.toggle("stale", v.link_state !== "live");
      if (el.vehicles.children[index] !== li) el.vehicles.insertBefore(li, el.vehicles.children[index] || null);
    });
    for (const li of existing.values()) li.remove();
    const n = state.vehicles.size;
    el.vehicleCount.textContent = listed.length < n ? `(${n}, ${listed.length} listed)` : `(${n})`;
    el.noVehicles.hidden = listed.length === n && n > 0;
    el.noVehicles.textContent = n === 0 ? "no vehicles yet" : `${n - listed.length} more on the map: zoom in, or click one, to list it`;
    renderSelected();
  }

  function nameOf(id) {
    const v = vehicleOf(id);
    return v ? shortName(v) : String(id);
  }

  function renderAlerts() {
    el.alerts.replaceChildren();
    for (const a of state.sortedAlerts.slice(0, MAX_ALERTS_LISTED)) {
      const li = document.createElement("li");
      if (a.kind === "conformance") {  // a vehicle leaving (or predicted to leave) its declared intent
        li.dataset.vehicle = String(a.vehicle);
        li.dataset.level = a.level;
        li.dataset.conformance = a.state;
        child(li, "span", "pair", `${nameOf(a.vehicle)} intent`);
        child(li, "span", "level", a.state.replace(/_/g, " "));
        child(li, "span", "ttl", a.reason);
        li.addEventListener("click", () => select(String(a.vehicle)));
        el.alerts.appendChild(li);
        continue;
      }
      li.dataset.pair = `${a.a}-${a.b}`;
      li.dataset.level = a.level;
      const t = ttl(a);
      li.dataset.timeToLossS = Number.isFinite(t) ? String(t) : "";
      child(li, "span", "pair", `${nameOf(a.a)} ↔ ${nameOf(a.b)}`);
      child(li, "span", "level", a.level);
      const ttlText = !Number.isFinite(t) ? "no loss in horizon" : t > 0 ? `loss in ${t.toFixed(1)} s` : "separation lost";
      child(li, "span", "ttl", ttlText);
      child(li, "span", "cpa",
        `closest ${fmt(a.h_dist_cpa_m)} m horizontal, ${fmt(a.v_dist_cpa_m)} m vertical in ${fmt(a.t_cpa_s - (state.tS ?? a.t_cpa_s))} s ` +
        `(minima ${fmt(a.h_sep_m, 0)} / ${fmt(a.v_sep_m, 0)} m)`);
      li.addEventListener("click", () => select(String(a.a)));
      el.alerts.appendChild(li);
    }
    const n = state.alerts.size;
    el.alertCount.textContent = n > MAX_ALERTS_LISTED ? `(${n}, ${MAX_ALERTS_LISTED} listed)` : `(${n})`;
    el.noAlerts.hidden = n > 0;
  }

  function select(id) {
    state.selected = id;
    for (const li of el.vehicles.children) li.classList.toggle("selected", li.dataset.vehicleId === id);
    sendView(); // the stream sends its full detail from the next frame on
    renderSelected();
    requestDraw();
  }

  function renderSelected() {
    const id = state.selected;
    el.selected.textContent = id || "none";
    const vehicle = id ? vehicleOf(id) : null;
    const v = vehicle ? vehicle.detail : null;
    if (!id) {
      el.selectedInfo.textContent = "click a vehicle on the map or in the list";
    } else if (!vehicle) {
      el.selectedInfo.textContent = "not in the stream (any more)";
    } else if (!v) {
      el.selectedInfo.textContent = `${shortName(vehicle)} · waiting for its detail`;
    } else {
      const fc = v.forecast;
      const model = fc ? `forecast ${fc.model}${fc.level ? `, ${Math.round(fc.level * 100)} % interval` : ", no interval"}` : "no forecast";
      const conf = v.conformance ? ` · intent: ${v.conformance.state.replace(/_/g, " ")} (${v.conformance.reason})` : "";
      el.selectedInfo.textContent = `${shortName(v)} · ${v.vehicle_type} · ${v.mode} · ${model}${v.plan ? " · plan declared" : ""}${conf}`;
    }
    el.selectedInfo.classList.toggle("empty", !v);
    drawAltitude();
  }

  // ---------------------------------------------------------------------------------------- the map

  function resizeCanvas(canvas) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth));
    const h = Math.max(1, Math.round(canvas.clientHeight));
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr);
      canvas.height = Math.round(h * dpr);
    }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return { ctx, w, h };
  }

  const toScreen = (x, y) => [view.w / 2 + (x - view.cx) * view.scale, view.h / 2 - (y - view.cy) * view.scale];
  const toWorld = (px, py) => [view.cx + (px - view.w / 2) / view.scale, view.cy - (py - view.h / 2) / view.scale];

  function fitView() {
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    const add = (p, r = 0) => {
      if (!p) return;
      x0 = Math.min(x0, p[0] - r); x1 = Math.max(x1, p[0] + r);
      y0 = Math.min(y0, p[1] - r); y1 = Math.max(y1, p[1] + r);
    };
    for (const vehicle of state.vehicles.values()) {
      add(vehicle.pos);
      const v = vehicle.detail;
      if (!v) continue;
      for (const p of v.track_enu_m || []) add(p);
      if (v.forecast) v.forecast.positions_m.forEach((p, i) => add(p, v.forecast.half_width_m ? Math.max(v.forecast.half_width_m[i][0], v.forecast.half_width_m[i][1]) : 0));
      if (v.plan) for (const p of v.plan.positions_m) add(p);
    }
    if (!Number.isFinite(x0) || view.w < 10 || view.h < 10) return;
    const span = Math.max(x1 - x0, y1 - y0, 60);
    const pad = 70;
    view.cx = (x0 + x1) / 2;
    view.cy = (y0 + y1) / 2;
    view.scale = Math.min((view.w - 2 * pad) / Math.max(x1 - x0, span * 0.25, 60), (view.h - 2 * pad) / Math.max(y1 - y0, span * 0.25, 60));
    view.fitted = true;
  }

  function niceStep(raw) {
    const p = 10 ** Math.floor(Math.log10(raw));
    const m = raw / p;
    return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
  }

  function requestDraw() {
    if (drawPending) return;
    drawPending = true;
    window.requestAnimationFrame(() => {
      drawPending = false;
      drawMap();
    });
  }

  function polyline(ctx, pts) {
    ctx.beginPath();
    pts.forEach((p, i) => {
      const [sx, sy] = toScreen(p[0], p[1]);
      if (i === 0) ctx.moveTo(sx, sy);
      else ctx.lineTo(sx, sy);
    });
  }

  function drawGrid(ctx) {
    const step = niceStep(90 / view.scale);
    const [wx0, wy1] = toWorld(0, 0);
    const [wx1, wy0] = toWorld(view.w, view.h);
    ctx.lineWidth = 1;
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = "#8a91a0";
    for (let x = Math.ceil(wx0 / step) * step; x <= wx1; x += step) {
      const [sx] = toScreen(x, 0);
      ctx.strokeStyle = Math.abs(x) < step / 2 ? "#b7bdc8" : "#eceef2";
      ctx.beginPath(); ctx.moveTo(sx + 0.5, 0); ctx.lineTo(sx + 0.5, view.h); ctx.stroke();
      ctx.textAlign = "center"; ctx.textBaseline = "bottom";
      ctx.fillText(`${Math.round(x)}`, sx, view.h - 30);
    }
    for (let y = Math.ceil(wy0 / step) * step; y <= wy1; y += step) {
      const [, sy] = toScreen(0, y);
      ctx.strokeStyle = Math.abs(y) < step / 2 ? "#b7bdc8" : "#eceef2";
      ctx.beginPath(); ctx.moveTo(0, sy + 0.5); ctx.lineTo(view.w, sy + 0.5); ctx.stroke();
      ctx.textAlign = "left"; ctx.textBaseline = "middle";
      ctx.fillText(`${Math.round(y)}`, 4, sy);
    }
    ctx.textAlign = "right"; ctx.textBaseline = "bottom";
    ctx.fillText("x east, m →", view.w - 8, view.h - 44);
    ctx.textAlign = "left"; ctx.textBaseline = "top";
    ctx.fillText("↑ y north, m", 40, 6);
  }

  function drawScaleBar(ctx) {
    const length = niceStep(120 / view.scale);
    const px = length * view.scale;
    const x = view.w - 16 - px, y = view.h - 14;
    ctx.strokeStyle = "#1d2330"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(x, y - 5); ctx.lineTo(x, y); ctx.lineTo(x + px, y); ctx.lineTo(x + px, y - 5); ctx.stroke();
    ctx.fillStyle = "#1d2330"; ctx.font = "12px system-ui, sans-serif"; ctx.textAlign = "center"; ctx.textBaseline = "bottom";
    ctx.fillText(length >= 1000 ? `${length / 1000} km` : `${length} m`, x + px / 2, y - 3);
  }

  function drawTube(ctx, fc, colour) {
    const pos = fc.positions_m, hw = fc.half_width_m;
    if (!hw || !pos.length) return;
    ctx.beginPath();
    const addEllipse = (p, h) => {
      const [sx, sy] = toScreen(p[0], p[1]);
      const rx = Math.max(1, h[0] * view.scale), ry = Math.max(1, h[1] * view.scale);
      ctx.moveTo(sx + rx, sy);
      ctx.ellipse(sx, sy, rx, ry, 0, 0, 2 * Math.PI);
    };
    for (let i = 0; i < pos.length; i++) {
      addEllipse(pos[i], hw[i]);
      if (i + 1 < pos.length) {
        for (let k = 1; k < TUBE_SUBSTEPS; k++) {
          const f = k / TUBE_SUBSTEPS;
          const lerp = (a, c) => a.map((value, j) => value + f * (c[j] - value));
          addEllipse(lerp(pos[i], pos[i + 1]), lerp(hw[i], hw[i + 1]));
        }
      }
    }
    ctx.fillStyle = colour;
    ctx.globalAlpha = 0.24;
    ctx.fill("nonzero"); // one fill of the union: overlaps do not darken
    // the edges: each point moved along the line's normal by the half-width in that direction
    if (pos.length > 1) {
      const left = [], right = [];
      for (let i = 0; i < pos.length; i++) {
        const p = pos[Math.max(0, i - 1)], q = pos[Math.min(pos.length - 1, i + 1)];
        const dx = q[0] - p[0], dy = q[1] - p[1], n = Math.hypot(dx, dy);
        if (n < 1e-9) continue;
        const nx = -dy / n, ny = dx / n;
        const r = 1 / Math.hypot(nx / Math.max(hw[i][0], 1e-6), ny / Math.max(hw[i][1], 1e-6));
        left.push([pos[i][0] + nx * r, pos[i][1] + ny * r]);
        right.push([pos[i][0] - nx * r, pos[i][1] - ny * r]);
      }
      ctx.strokeStyle = colour; ctx.lineWidth = 1; ctx.globalAlpha = 0.55;
      for (const edge of [left, right]) if (edge.length > 1) { polyline(ctx, edge); ctx.stroke(); }
    }
    ctx.globalAlpha = 1;
  }

  function interpolate(ts, ps, t) {
    if (!ts || !ts.length) return null;
    if (t <= ts[0]) return ps[0];
    for (let i = 1; i < ts.length; i++) {
      if (t <= ts[i]) {
        const f = (t - ts[i - 1]) / (ts[i] - ts[i - 1] || 1);
        return ps[i - 1].map((value, j) => value + f * (ps[i][j] - value));
      }
    }
    return ps[ps.length - 1];
  }

  function label(ctx, text, x, y, colour, background = "rgba(255,255,255,0.88)") {
    ctx.font = "600 12px system-ui, sans-serif";
    const w = ctx.measureText(text).width + 8;
    ctx.fillStyle = background;
    ctx.fillRect(x - w / 2, y - 9, w, 18);
    ctx.strokeStyle = colour; ctx.lineWidth = 1;
    ctx.strokeRect(x - w / 2 + 0.5, y - 8.5, w - 1, 17);
    ctx.fillStyle = colour; ctx.textAlign = "center"; ctx.textBaseline = "middle";
    ctx.fillText(text, x, y + 0.5);
  }

  function drawMap() {
    const { ctx, w, h } = resizeCanvas(el.map);
    const first = !view.fitted;
    view.w = w; view.h = h;
    if (first && view.auto) fitView();
    ctx.clearRect(0, 0, w, h);
    ctx.fillStyle = "#ffffff"; ctx.fillRect(0, 0, w, h);
    drawGrid(ctx);
    const vehicles = [...state.vehicles.values()];
    const detailed = vehicles.filter((v) => v.detail);
    for (const vehicle of detailed) if (vehicle.detail.forecast) drawTube(ctx, vehicle.detail.forecast, colourOf(vehicle));
    for (const vehicle of detailed) {
      const colour = colourOf(vehicle), v = vehicle.detail, here = vehicle.pos;
      if (v.plan && v.plan.positions_m.length) {
        const pts = here ? [here, ...v.plan.positions_m] : v.plan.positions_m;
        ctx.setLineDash([7, 5]); ctx.strokeStyle = colour; ctx.lineWidth = 1.6;
        polyline(ctx, pts); ctx.stroke(); ctx.setLineDash([]);
        ctx.fillStyle = colour;
        for (const p of v.plan.positions_m) { const [sx, sy] = toScreen(p[0], p[1]); ctx.fillRect(sx - 3, sy - 3, 6, 6); }
      }
      if (v.track_enu_m && v.track_enu_m.length > 1) {
        ctx.strokeStyle = colour; ctx.lineWidth = 1.5; ctx.globalAlpha = 0.9;
        polyline(ctx, v.track_enu_m); ctx.stroke(); ctx.globalAlpha = 1;
      }
      if (v.forecast && v.forecast.positions_m.length) {
        const pts = here ? [here, ...v.forecast.positions_m] : v.forecast.positions_m;
        ctx.strokeStyle = colour; ctx.lineWidth = 2.2;
        polyline(ctx, pts); ctx.stroke();
        const fc = v.forecast, t0 = state.tS ?? fc.t_s[0];
        ctx.fillStyle = colour;
        let lastMark = -Infinity;
        fc.t_s.forEach((t, i) => {
          if (t - t0 >= lastMark + 10 - 1e-6 || i === fc.t_s.length - 1) {
            lastMark = Math.floor((t - t0) / 10) * 10;
            const [sx, sy] = toScreen(fc.positions_m[i][0], fc.positions_m[i][1]);
            ctx.beginPath(); ctx.arc(sx, sy, 2.2, 0, 2 * Math.PI); ctx.fill();
          }
        });
        const end = fc.positions_m[fc.positions_m.length - 1];
        const [ex, ey] = toScreen(end[0], end[1]);
        ctx.font = "11px system-ui, sans-serif"; ctx.textAlign = "left"; ctx.textBaseline = "bottom";
        ctx.fillText(`+${Math.round(fc.t_s[fc.t_s.length - 1] - t0)} s`, ex + 4, ey - 2);
      }
    }
    // conflicts: the pair joined in the alert's colour, the predicted closest approach, the time to loss
    for (const a of [...state.sortedAlerts].reverse()) {
      const va = vehicleOf(a.a), vb = vehicleOf(a.b);
      if (!va || !vb || !va.pos || !vb.pos) continue;
      const colour = LEVEL_COLOUR[a.level] || LEVEL_COLOUR.advisory;
      const [ax, ay] = toScreen(va.pos[0], va.pos[1]);
      const [bx, by] = toScreen(vb.pos[0], vb.pos[1]);
      ctx.strokeStyle = colour; ctx.lineWidth = 3; ctx.globalAlpha = 0.85;
      ctx.beginPath(); ctx.moveTo(ax, ay); ctx.lineTo(bx, by); ctx.stroke();
      ctx.globalAlpha = 1;
      for (const [sx, sy] of [[ax, ay], [bx, by]]) {
        ctx.lineWidth = 3; ctx.beginPath(); ctx.arc(sx, sy, 13, 0, 2 * Math.PI); ctx.stroke();
      }
      const fa = va.detail && va.detail.forecast, fb = vb.detail && vb.detail.forecast;
      const pa = fa && interpolate(fa.t_s, fa.positions_m, a.t_cpa_s);
      const pb = fb && interpolate(fb.t_s, fb.positions_m, a.t_cpa_s);
      if (pa && pb) {
        ctx.lineWidth = 2;
        for (const p of [pa, pb]) {
          const [sx, sy] = toScreen(p[0], p[1]);
          ctx.beginPath(); ctx.moveTo(sx - 5, sy - 5); ctx.lineTo(sx + 5, sy + 5); ctx.moveTo(sx + 5, sy - 5); ctx.lineTo(sx - 5, sy + 5); ctx.stroke();
        }
      }
      const t = ttl(a);
      const text = `${a.level.toUpperCase()} · ${!Number.isFinite(t) ? "no loss in horizon" : t > 0 ? `loss in ${t.toFixed(0)} s` : "separation lost"}`;
      label(ctx, text, (ax + bx) / 2, (ay + by) / 2 - 22, colour);
    }
    // the vehicles on screen: markers with a heading and a label when few, dots (one path per colour) when many
    const onScreen = [];
    for (const v of vehicles) {
      if (!v.pos) continue;
      const [sx, sy] = toScreen(v.pos[0], v.pos[1]);
      if (sx >= -20 && sy >= -20 && sx <= w + 20 && sy <= h + 20) onScreen.push([v, sx, sy]);
    }
    if (onScreen.length > LABELS_UP_TO) {
      const byColour = new Map();
      for (const item of onScreen) {
        const c = colourOf(item[0]);
        if (!byColour.has(c)) byColour.set(c, []);
        byColour.get(c).push(item);
      }
      for (const [colour, items] of byColour) {
        ctx.fillStyle = colour;
        ctx.beginPath();
        for (const [, sx, sy] of items) ctx.rect(sx - 2, sy - 2, 4, 4);
        ctx.fill();
      }
    }
    for (const [v, sx, sy] of onScreen) {
      const many = onScreen.length > LABELS_UP_TO;
      if (many && !v.detail && v.id !== state.selected) continue;
      const colour = colourOf(v);
      if (v.id === state.selected) {
        ctx.strokeStyle = "#1d2330"; ctx.lineWidth = 1.5; ctx.setLineDash([3, 3]);
        ctx.beginPath(); ctx.arc(sx, sy, 19, 0, 2 * Math.PI); ctx.stroke(); ctx.setLineDash([]);
      }
      if (v.heading !== null && v.heading !== undefined) {
        const rad = (v.heading * Math.PI) / 180;
        ctx.strokeStyle = colour; ctx.lineWidth = 2;
        ctx.beginPath(); ctx.moveTo(sx, sy); ctx.lineTo(sx + Math.sin(rad) * 16, sy - Math.cos(rad) * 16); ctx.stroke();
      }
      ctx.beginPath(); ctx.arc(sx, sy, 7, 0, 2 * Math.PI);
      ctx.fillStyle = v.link_state === "live" ? colour : "#ffffff"; ctx.fill();
      ctx.strokeStyle = v.link_state === "live" ? "#ffffff" : colour; ctx.lineWidth = 2; ctx.stroke();
      ctx.font = "600 12px system-ui, sans-serif"; ctx.fillStyle = "#1d2330"; ctx.textAlign = "left"; ctx.textBaseline = "top";
      ctx.fillText(`${shortName(v)}  z ${fmt(v.pos[2], 0)} m`, sx + 10, sy + 8);
    }
    drawScaleBar(ctx);
    if (!vehicles.length) {
      ctx.fillStyle = "#8a91a0"; ctx.font = "14px system-ui, sans-serif"; ctx.textAlign = "center"; ctx.textBaseline = "middle";
      ctx.fillText(state.phase === "connected" ? "no vehicles in the stream" : "waiting for the stream…", w / 2, h / 2);
    }
    el.map.dataset.vehicles = String(vehicles.length);
    el.map.dataset.drawn = String(onScreen.length);
    el.map.dataset.alerts = String(state.alerts.size);
    updateReadout();
    sendView();
  }

  // The service converts (GET /v1/frame/geodetic, exact on the WGS-84 ellipsoid): the page does no
  // geodesy of its own. One request at a time; the read-out shows the last answer for where it was.
  const geo = { key: null, inFlight: false, lastAt: 0, answer: null, error: null };

  function authHeaders() {
    const jwt = fragment.get("access_token") || query.get("access_token");
    const key = fragment.get("api_key") || query.get("api_key");
    if (jwt) return { Authorization: `Bearer ${jwt}` };
    return key ? { "X-API-Key": key } : {};
  }

  function requestGeodetic(x, y) {
    const key = `${x.toFixed(1)},${y.toFixed(1)}`;
    const now = performance.now();
    if (key === geo.key || geo.inFlight || now - geo.lastAt < GEO_MIN_INTERVAL_MS) {
      if (key !== geo.key && !geo.inFlight) setTimeout(updateReadout, GEO_MIN_INTERVAL_MS);
      return;
    }
    geo.inFlight = true;
    geo.lastAt = now;
    const url = new URL("v1/frame/geodetic", window.location.href);
    url.search = "";
    url.hash = "";
    url.searchParams.set("east_m", x.toFixed(2));
    url.searchParams.set("north_m", y.toFixed(2));
    url.searchParams.set("alt_reference", "amsl");
    fetch(url, { headers: authHeaders() })
      .then((r) => (r.ok ? r.json() : r.json().then((b) => Promise.reject(new Error(b.detail || `HTTP ${r.status}`)))))
      .then((p) => { geo.answer = { key, lat: p.lat_deg, lon: p.lng_deg }; geo.error = null; })
      .catch((err) => { geo.error = err.message; })
      .finally(() => { geo.key = key; geo.inFlight = false; updateReadout(); });
  }

  function latLonText(lat, lon) {
    return `${Math.abs(lat).toFixed(6)}° ${lat >= 0 ? "N" : "S"}, ${Math.abs(lon).toFixed(6)}° ${lon >= 0 ? "E" : "W"}`;
  }

  function updateReadout() {
    const hovering = pointer.x !== null;
    const [x, y] = hovering ? toWorld(pointer.x, pointer.y) : [view.cx, view.cy];
    let text = `${hovering ? "pointer" : "view centre"}: x ${x.toFixed(1)} m east, y ${y.toFixed(1)} m north`;
    if (state.reference) {
      requestGeodetic(x, y);
      if (geo.answer) {
        text += ` · ${latLonText(geo.answer.lat, geo.answer.lon)} (WGS-84${geo.answer.key === `${x.toFixed(1)},${y.toFixed(1)}` ? "" : ", updating"})`;
        el.latlon.dataset.lat = geo.answer.lat.toFixed(7);
        el.latlon.dataset.lon = geo.answer.lon.toFixed(7);
      } else if (geo.error) {
        text += ` · no latitude/longitude: ${geo.error}`;
      }
    } else {
      text += " · no geodetic reference yet";
    }
    el.latlon.textContent = text;
  }

  // -------------------------------------------------------------------------------- the altitude chart

  function drawAltitude() {
    const { ctx, w, h } = resizeCanvas(el.alt);
    ctx.clearRect(0, 0, w, h);
    ctx.fillStyle = "#ffffff"; ctx.fillRect(0, 0, w, h);
    const id = state.selected;
    const vehicle = id ? vehicleOf(id) : null;
    const v = vehicle ? vehicle.detail : null; // the selected vehicle's detail, in full
    el.alt.dataset.vehicleId = v ? id : "";
    if (!v || state.tS === null) {
      el.alt.dataset.points = "0";
      ctx.fillStyle = "#8a91a0"; ctx.font = "13px system-ui, sans-serif"; ctx.textAlign = "center"; ctx.textBaseline = "middle";
      ctx.fillText(id ? "no data for this vehicle" : "select a vehicle", w / 2, h / 2);
      return;
    }
    const now = state.tS;
    const past = (state.history.get(id) || []).map(([t, z]) => [t - now, z]);
    // before what this page saw itself: the stream's track, about one point a second, at the
    // times it gives (track_t_s); a stream without them gets times spaced by the nominal step
    const older = [];
    const track = v.track_enu_m || [];
    const trackT = Array.isArray(v.track_t_s) && v.track_t_s.length === track.length ? v.track_t_s : null;
    const newest = now - (Number(v.data_age_s) || 0);
    const seenFrom = past.length ? past[0][0] + now : Infinity;
    const step = Math.max(TRACK_STEP_S, state.periodS);
    for (let i = track.length - 1, k = 0; i >= 0; i--, k++) {
      const t = trackT ? trackT[i] : newest - k * step;
      if (t < seenFrom - 0.5 * step) older.unshift([t - now, track[i][2]]);
    }
    const fc = v.forecast;
    const future = fc ? fc.t_s.map((t, i) => [t - now, fc.positions_m[i][2], fc.half_width_m ? fc.half_width_m[i][2] : null]) : [];
    const plan = v.plan ? v.plan.t_s.map((t, i) => [t - now, v.plan.positions_m[i][2]]) : [];
    let t0 = -30, t1 = 10, z0 = Infinity, z1 = -Infinity;
    for (const [t, z] of [...older, ...past]) { t0 = Math.min(t0, t); z0 = Math.min(z0, z); z1 = Math.max(z1, z); }
    for (const [t, z, hz] of future) { t1 = Math.max(t1, t); z0 = Math.min(z0, z - (hz || 0)); z1 = Math.max(z1, z + (hz || 0)); }
    t0 = Math.max(t0, -HISTORY_KEEP_S);
    for (const [t, z] of plan) if (t >= t0 && t <= t1) { z0 = Math.min(z0, z); z1 = Math.max(z1, z); }
    if (v.position_enu_m) { z0 = Math.min(z0, v.position_enu_m[2]); z1 = Math.max(z1, v.position_enu_m[2]); }
    if (!Number.isFinite(z0)) { z0 = 0; z1 = 10; }
    const zpad = Math.max(2, (z1 - z0) * 0.12);
    z0 -= zpad; z1 += zpad;
    const L = 40, R = 10, T = 10, B = 26;
    const X = (t) => L + ((t - t0) / (t1 - t0)) * (w - L - R);
    const Y = (z) => T + (1 - (z - z0) / (z1 - z0)) * (h - T - B);
    ctx.font = "11px system-ui, sans-serif"; ctx.fillStyle = "#687083"; ctx.lineWidth = 1;
    const tStep = niceStep((t1 - t0) / 6), zStep = niceStep((z1 - z0) / 5);
    for (let t = Math.ceil(t0 / tStep) * tStep; t <= t1; t += tStep) {
      ctx.strokeStyle = Math.abs(t) < tStep / 2 ? "#9aa1ae" : "#eceef2";
      ctx.beginPath(); ctx.moveTo(X(t) + 0.5, T); ctx.lineTo(X(t) + 0.5, h - B); ctx.stroke();
      ctx.textAlign = "center"; ctx.textBaseline = "top"; ctx.fillText(`${Math.round(t)}`, X(t), h - B + 3);
    }
    for (let z = Math.ceil(z0 / zStep) * zStep; z <= z1; z += zStep) {
      ctx.strokeStyle = "#eceef2";
      ctx.beginPath(); ctx.moveTo(L, Y(z) + 0.5); ctx.lineTo(w - R, Y(z) + 0.5); ctx.stroke();
      ctx.textAlign = "right"; ctx.textBaseline = "middle"; ctx.fillText(`${+z.toFixed(1)}`, L - 4, Y(z));
    }
    ctx.textAlign = "right"; ctx.textBaseline = "bottom"; ctx.fillText("t − now, s", w - R, h - 1);
    ctx.save(); ctx.translate(10, T); ctx.rotate(-Math.PI / 2); ctx.textAlign = "right"; ctx.textBaseline = "top";
    ctx.fillText("z, m", 0, -8); ctx.restore();
    const colour = colourOf(vehicle);
    let points = 0;
    ctx.save();
    ctx.beginPath(); ctx.rect(L, T, w - L - R, h - T - B); ctx.clip();
    if (future.length && future[0][2] !== null) {
      ctx.beginPath();
      future.forEach(([t, z, hz], i) => (i ? ctx.lineTo(X(t), Y(z + hz)) : ctx.moveTo(X(t), Y(z + hz))));
      for (let i = future.length - 1; i >= 0; i--) ctx.lineTo(X(future[i][0]), Y(future[i][1] - future[i][2]));
      ctx.closePath(); ctx.fillStyle = colour; ctx.globalAlpha = 0.2; ctx.fill(); ctx.globalAlpha = 1;
    }
    if (plan.length) {
      ctx.setLineDash([6, 4]); ctx.strokeStyle = colour; ctx.lineWidth = 1.4; ctx.beginPath();
      plan.forEach(([t, z], i) => (i ? ctx.lineTo(X(t), Y(z)) : ctx.moveTo(X(t), Y(z))));
      ctx.stroke(); ctx.setLineDash([]);
      points += plan.length;
    }
    if (older.length) {
      ctx.strokeStyle = "#9aa1ae"; ctx.lineWidth = 1.5; ctx.beginPath();
      older.forEach(([t, z], i) => (i ? ctx.lineTo(X(t), Y(z)) : ctx.moveTo(X(t), Y(z))));
      if (past.length) ctx.lineTo(X(past[0][0]), Y(past[0][1]));
      ctx.stroke();
      points += older.length;
    }
    if (past.length) {
      ctx.strokeStyle = "#1d2330"; ctx.lineWidth = 1.5; ctx.beginPath();
      past.forEach(([t, z], i) => (i ? ctx.lineTo(X(t), Y(z)) : ctx.moveTo(X(t), Y(z))));
      ctx.stroke();
      points += past.length;
    }
    if (future.length) {
      ctx.strokeStyle = colour; ctx.lineWidth = 2.2; ctx.beginPath();
      if (past.length) ctx.moveTo(X(past[past.length - 1][0]), Y(past[past.length - 1][1]));
      future.forEach(([t, z], i) => (i || past.length ? ctx.lineTo(X(t), Y(z)) : ctx.moveTo(X(t), Y(z))));
      ctx.stroke();
      points += future.length;
    }
    ctx.restore();
    ctx.textAlign = "left"; ctx.textBaseline = "top"; ctx.font = "11px system-ui, sans-serif"; ctx.fillStyle = "#687083";
    const lvl = fc && fc.level ? `${Math.round(fc.level * 100)} % interval` : "no interval";
    ctx.fillText(`${shortName(v)} · ${fc ? fc.model : "no forecast"} · ${lvl}`, L + 4, T + 2);
    el.alt.dataset.points = String(points);
  }

  // ------------------------------------------------------------------------------------- interaction

  function pick(px, py) {
    let best = null, bestD = PICK_RADIUS_PX;
    for (const v of state.vehicles.values()) {
      if (!v.pos) continue;
      const [sx, sy] = toScreen(v.pos[0], v.pos[1]);
      const d = Math.hypot(sx - px, sy - py);
      if (d <= bestD) { best = v.id; bestD = d; }
    }
    return best;
  }

  function setAuto(on) {
    view.auto = on;
    el.fit.setAttribute("aria-pressed", on ? "true" : "false");
    if (on) fitView();
    requestDraw();
  }

  function local(event) {
    const r = el.map.getBoundingClientRect();
    return [event.clientX - r.left, event.clientY - r.top];
  }

  el.map.addEventListener("pointerdown", (event) => {
    const [x, y] = local(event);
    pointer.down = { x, y, cx: view.cx, cy: view.cy };
    pointer.moved = false;
    el.map.setPointerCapture(event.pointerId);
  });
  el.map.addEventListener("pointermove", (event) => {
    const [x, y] = local(event);
    pointer.x = x; pointer.y = y;
    const d = pointer.down;
    if (d) {
      if (Math.hypot(x - d.x, y - d.y) > 4) {
        if (!pointer.moved) setAuto(false);
        pointer.moved = true;
        el.map.classList.add("dragging");
      }
      if (pointer.moved) {
        view.cx = d.cx - (x - d.x) / view.scale;
        view.cy = d.cy + (y - d.y) / view.scale;
        requestDraw();
        return;
      }
    }
    updateReadout();
  });
  el.map.addEventListener("pointerup", (event) => {
    const [x, y] = local(event);
    if (pointer.down && !pointer.moved) {
      const id = pick(x, y);
      if (id) select(id);
    }
    pointer.down = null;
    el.map.classList.remove("dragging");
  });
  el.map.addEventListener("pointerleave", () => {
    if (pointer.down) return;
    pointer.x = pointer.y = null;
    updateReadout();
  });
  el.map.addEventListener("wheel", (event) => {
    event.preventDefault();
    const [x, y] = local(event);
    const [wx, wy] = toWorld(x, y);
    const factor = Math.exp(-event.deltaY * (event.deltaMode === 1 ? 0.05 : 0.0015));
    view.scale = Math.min(200, Math.max(0.001, view.scale * factor));
    // keep the point under the pointer where it is
    view.cx = wx - (x - view.w / 2) / view.scale;
    view.cy = wy + (y - view.h / 2) / view.scale;
    setAuto(false);
  }, { passive: false });
  el.fit.addEventListener("click", () => setAuto(true));
  window.addEventListener("resize", () => {
    if (view.auto) view.fitted = false;
    requestDraw();
    drawAltitude();
  });
  window.setInterval(updateStatus, 1000); // the "no snapshot lately" and the retry countdown

  // for tests and the console: where a vehicle is drawn (CSS pixels from the map's top left corner)
  window.trajcast = Object.freeze({
    screenOf: (id) => {
      const v = vehicleOf(id);
      return v && v.pos ? toScreen(v.pos[0], v.pos[1]) : null;
    },
    selected: () => state.selected,
    sentView: () => state.sentView, // the last subscribe message the page sent (its view), JSON
    view: () => ({ cx: view.cx, cy: view.cy, scale: view.scale, auto: view.auto }),
    // what the page received from the stream: characters (bytes: the JSON is ASCII), frames, vehicles held
    received: () => ({ bytes: state.bytes, frames: state.frames, seq: state.seq, vehicles: state.vehicles.size, detailed: [...state.vehicles.values()].filter((v) => v.detail).length }),
    // the ids of the vehicles drawn within the map (CSS pixels), for tests
    idsOnScreen: (limit) => {
      const out = [];
      for (const v of state.vehicles.values()) {
        if (!v.pos) continue;
        const [sx, sy] = toScreen(v.pos[0], v.pos[1]);
        if (sx > 40 && sy > 40 && sx < view.w - 40 && sy < view.h - 40) out.push(v.id);
        if (out.length >= limit) break;
      }
      return out;
    },
  });

  setAuto(true);
  renderSelected();
  requestDraw();
  connect();
})();
