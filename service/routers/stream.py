"""``GET /v1/stream``: the live stream over a WebSocket (message format in :mod:`service.stream`).

Connection: ``ws://HOST/v1/stream?vehicles=1,2&area=x_min,y_min,x_max,y_max&m_per_px=2&selected=1``
(the client's view; ``max_detail`` too). The socket is accepted
first, then checked, so that every refusal is a close frame with a code and a reason:

- a browser page of another origin (``Origin`` not this service's own nor in ``allowed_origins``):
  close 1008, also with auth off, before anything is sent (clients that send no ``Origin`` pass);
- credentials, as for the REST API: ``Authorization: Bearer``, ``X-API-Key``, ``?access_token=<jwt>`` or
  ``?api_key=<key>`` (browsers cannot set headers); with none of them the server waits
  ``AUTH_WAIT_S`` for a first message ``{"type": "auth", "token": "<jwt or API key>"}``. Missing or bad
  credentials, or no ``trajcast.read``: close 1008 (policy violation); JWKS unreachable: 1013;
- a bad ``vehicles``, ``area``, ``m_per_px``, ``max_detail`` or ``selected``: close 1008, the reason
  naming the parameter;
- the hub full (``stream_max_clients``): close 1013 (try again later);
- a token that expires while the stream runs: close 1008 ("token expired"), reconnect with a new one.

Then ``hello``, a ``frame`` every live cycle (the first in full, then what changed), and replies to the client's ``subscribe`` messages
(``subscribed``, or ``error`` naming the field; the stream goes on). One task sends (every send with
the hub's timeout: a client whose send times out is dropped), one receives.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import time
from dataclasses import dataclass

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from service.auth import (
    ACCESS_TOKEN_QUERY,
    ANONYMOUS,
    API_KEY_HEADER,
    Authenticator,
    AuthFailure,
    AuthMethod,
    Principal,
    Scope,
    authenticate_websocket,
    authenticator_from_state,
)
from service.request_guards import OriginPolicy
from service.schemas.stream import QUERY_PARAMETERS, AuthMessage, StreamInputError, filter_from_query, parse_client_message
from service.state import Services
from service.stream.frames import TRACK_S
from service.stream.hub import HubFullError, StreamClient, StreamHub
from trajcast import __version__
from trajcast.errors import AuthError, ForbiddenError

log = logging.getLogger(__name__)

router = APIRouter(prefix="/v1", tags=["stream"])

SAME_ORIGIN = OriginPolicy(())  # an app without a policy of its own: the service's own pages only
API_KEY_QUERY = "api_key"
AUTH_WAIT_S = 5.0  # how long a connection without credentials may take to send its auth message
CLOSE_TIMEOUT_S = 1.0
MAX_REASON_BYTES = 123  # a close frame's reason (RFC 6455 §5.5)

POLICY_VIOLATION = 1008
TRY_AGAIN_LATER = 1013
GOING_AWAY = 1001


class _End(enum.Enum):
    DISCONNECTED = "disconnected"  # the client went away
    DROPPED = "dropped"  # a send timed out
    CLOSE = "close"  # close with a code and reason


@dataclass(frozen=True)
class _Outcome:
    end: _End
    code: int = 1000
    reason: str = ""


def _reason(text: str) -> str:
    data = text.encode()
    if len(data) <= MAX_REASON_BYTES:
        return text
    return data[: MAX_REASON_BYTES - 3].decode(errors="ignore") + "..."


async def _close(ws: WebSocket, code: int, reason: str) -> None:
    """Close, unless the client is gone; bounded (a client that does not read may never take it)."""
    if ws.application_state is not WebSocketState.CONNECTED or ws.client_state is not WebSocketState.CONNECTED:
        return
    with contextlib.suppress(WebSocketDisconnect, RuntimeError, OSError, TimeoutError):
        await asyncio.wait_for(ws.close(code, _reason(reason)), CLOSE_TIMEOUT_S)


def _abort(ws: WebSocket) -> bool:
    """Drop the TCP connection at once (best effort): a slow client's unsent bytes are discarded and
    their memory freed, instead of waiting for it to read a close frame it is not reading (uvicorn's
    ``transport.close()`` waits for the buffer to drain, which such a client may never let happen).
    ASGI has no message for it; under uvicorn the ASGI ``receive`` (passed unwrapped through the
    middleware, unlike ``send``) is a method of the connection's protocol, which holds the transport.
    False when that is not so (another server): the caller then closes politely."""
    for channel in (getattr(ws, "_receive", None), getattr(ws, "_send", None)):
        abort = getattr(getattr(getattr(channel, "__self__", None), "transport", None), "abort", None)
        if callable(abort):
            abort()
            return True
    return False


def _has_credentials(ws: WebSocket) -> bool:
    q = ws.query_params
    return bool(ws.headers.get("authorization") or ws.headers.get(API_KEY_HEADER) or q.get(ACCESS_TOKEN_QUERY) or q.get(API_KEY_QUERY))


def _looks_like_jwt(token: str) -> bool:
    parts = token.split(".")
    return len(parts) == 3 and all(parts[:2])


def authenticate_stream(ws: WebSocket, authenticator: Authenticator, first_message: str | None) -> Principal:
    """The stream's principal with ``trajcast.read``, from the headers, the query (``access_token``, or
    ``api_key``) or the first message's token (a JWT, or else an API key). Blocking (a JWKS URL may be
    fetched): run it in a worker thread. Raises AuthError, ForbiddenError."""
    if not authenticator.enabled:
        return ANONYMOUS
    keys = [v for v in ws.query_params.getlist(API_KEY_QUERY) if v]
    if ws.headers.get(API_KEY_HEADER):
        keys.append(ws.headers[API_KEY_HEADER])
    if first_message is not None and not _looks_like_jwt(first_message):
        keys.append(first_message)
        first_message = None
    if len(keys) > 1:
        raise AuthError("send the API key in one place only (X-API-Key header, api_key query or first message)", reason=AuthFailure.AMBIGUOUS)
    if not keys:
        return authenticate_websocket(ws, first_message, scope=Scope.READ, get_authenticator=lambda _: authenticator)
    if first_message is not None or ws.headers.get("authorization") or ws.query_params.get(ACCESS_TOKEN_QUERY):
        raise AuthError("send either a bearer token or an API key, not both", reason=AuthFailure.AMBIGUOUS)
    principal = authenticator.authenticate(None, keys[0])
    principal.require(Scope.READ)
    return principal


async def _first_message_token(ws: WebSocket) -> str | None:
    """The token of the auth message a connection without credentials must send first; None after
    closing the socket (or when the client left)."""
    try:
        message = await asyncio.wait_for(ws.receive(), AUTH_WAIT_S)
    except TimeoutError:
        hint = f"send {{'type': 'auth', 'token': ...}} within {AUTH_WAIT_S:g} s, or ?{ACCESS_TOKEN_QUERY}= / ?{API_KEY_QUERY}="
        await _close(ws, POLICY_VIOLATION, f"missing credentials: {hint}")
        return None
    if message["type"] == "websocket.disconnect":
        return None
    try:
        parsed = parse_client_message(message.get("text"))
    except StreamInputError as err:
        await _close(ws, POLICY_VIOLATION, f"missing credentials: the first message must be an auth message ({err})")
        return None
    if not isinstance(parsed, AuthMessage):
        await _close(ws, POLICY_VIOLATION, "missing credentials: the first message must be {'type': 'auth', 'token': ...}")
        return None
    return parsed.token


async def _authenticate(ws: WebSocket) -> Principal | None:
    """The principal, or None after closing the socket (or when the client left)."""
    authenticator = authenticator_from_state(ws)
    if not authenticator.enabled:
        return ANONYMOUS
    first: str | None = None
    if not _has_credentials(ws):
        first = await _first_message_token(ws)
        if first is None:
            return None
    try:
        return await asyncio.to_thread(authenticate_stream, ws, authenticator, first)
    except ForbiddenError as err:
        await _close(ws, POLICY_VIOLATION, str(err))
    except AuthError as err:
        code = TRY_AGAIN_LATER if err.reason == AuthFailure.JWKS_UNAVAILABLE else POLICY_VIOLATION
        await _close(ws, code, str(err))
    return None


def _auth_name(principal: Principal) -> str:
    return "off" if principal.method is AuthMethod.NONE else principal.method.value


async def _send_loop(ws: WebSocket, client: StreamClient, timeout_s: float, expires_at: float | None, leeway_s: float) -> _Outcome:
    while True:
        text = await client.next_message()
        if text is None:
            return _Outcome(_End.CLOSE, GOING_AWAY, "the stream is closing")
        if expires_at is not None and time.time() > expires_at + leeway_s:
            return _Outcome(_End.CLOSE, POLICY_VIOLATION, "token expired: reconnect with a new token")
        try:
            await asyncio.wait_for(ws.send_text(text), timeout_s)
        except TimeoutError:
            return _Outcome(_End.DROPPED)
        except (WebSocketDisconnect, RuntimeError, OSError):
            return _Outcome(_End.DISCONNECTED)
        client.sent += 1


async def _receive_loop(ws: WebSocket, client: StreamClient) -> _Outcome:
    while True:
        try:
            message = await ws.receive()
        except (WebSocketDisconnect, RuntimeError, OSError):
            return _Outcome(_End.DISCONNECTED)
        if message["type"] == "websocket.disconnect":
            return _Outcome(_End.DISCONNECTED)
        try:
            parsed = parse_client_message(message.get("text"), client.filter)
        except StreamInputError as err:
            client.say({"type": "error", "message": str(err)})
            continue
        if isinstance(parsed, AuthMessage):
            log.debug("stream client %d: auth message ignored (already authenticated)", client.id)
            continue
        client.filter = parsed.filter
        client.say({"type": "subscribed", **parsed.filter.describe()})


@router.websocket("/stream", name="stream")
async def stream(websocket: WebSocket) -> None:
    """Vehicle states, tracks, plans, forecasts and conflict alerts, once per live cycle (see the module)."""
    services: Services = websocket.app.state.services
    hub: StreamHub | None = services.stream
    await websocket.accept()
    origin = websocket.headers.get("origin")
    policy: OriginPolicy = getattr(websocket.app.state, "origin_policy", SAME_ORIGIN)
    if origin is not None and not policy.allows(origin, websocket.url.scheme, websocket.headers.get("host")):
        log.info("stream: refused a page of origin %r", origin)
        await _close(websocket, POLICY_VIOLATION, f"{policy.refusal(origin)} open the stream")
        return
    if hub is None or hub.closed:
        await _close(websocket, TRY_AGAIN_LATER, "the stream is not running")
        return
    principal = await _authenticate(websocket)
    if principal is None:
        return
    query = {name: websocket.query_params.getlist(name) for name in QUERY_PARAMETERS}
    try:
        flt = filter_from_query(query)
    except StreamInputError as err:
        await _close(websocket, POLICY_VIOLATION, str(err))
        return
    peer = f"{websocket.client.host}:{websocket.client.port}" if websocket.client else ""
    try:
        client = hub.register(flt, peer)
    except HubFullError as err:
        services.metrics.rejected.labels("stream_full").inc()
        await _close(websocket, TRY_AGAIN_LATER, str(err))
        return
    log.info("stream client %d (%s, %s) connected; %d clients", client.id, peer, principal.subject, len(hub.clients))
    period_s = services.settings.live_period_s
    client.say({"type": "hello", "auth": _auth_name(principal), "period_s": period_s, "version": __version__, "track_s": TRACK_S, **flt.describe()})
    leeway = authenticator_from_state(websocket).config.leeway_s
    sender = asyncio.create_task(_send_loop(websocket, client, hub.send_timeout_s, principal.expires_at, leeway), name=f"stream-send-{client.id}")
    receiver = asyncio.create_task(_receive_loop(websocket, client), name=f"stream-receive-{client.id}")
    outcome = _Outcome(_End.DISCONNECTED)
    try:
        done, _ = await asyncio.wait({sender, receiver}, return_when=asyncio.FIRST_COMPLETED)
        outcome = next(iter(done)).result()
        if outcome.end is _End.DROPPED:
            hub.dropped += 1  # counted before the client leaves the hub: whoever sees it gone sees it counted
    finally:
        hub.unregister(client)
        for task in (sender, receiver):
            task.cancel()
        for task in (sender, receiver):
            with contextlib.suppress(asyncio.CancelledError):
                await task
    if outcome.end is _End.DROPPED:
        log.warning("stream client %d (%s) dropped: a send took longer than %g s", client.id, peer, hub.send_timeout_s)
        if not _abort(websocket):
            await _close(websocket, TRY_AGAIN_LATER, "too slow: dropped")
    elif outcome.end is _End.CLOSE:
        await _close(websocket, outcome.code, outcome.reason)
    log.info("stream client %d (%s) gone: %s; %d clients", client.id, peer, outcome.end.value, len(hub.clients))
