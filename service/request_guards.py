"""Request hygiene in front of the routes, each refusal a JSON ``detail`` naming what to change:

- :class:`TrustedHosts`: a ``Host`` header that is not one of the service's names is refused (400
  for HTTP, the WebSocket handshake refused) — a web page that rebinds its own DNS name to this
  machine cannot reach the service;
- :class:`OriginPolicy`: the browser origins that may open the stream (``GET /v1/stream``) and send
  POST / PUT / PATCH / DELETE: the service's own origin, plus ``allowed_origins``. A request without
  ``Origin`` (curl, scripts, the CLI: not a browser) is allowed;
- :class:`BodyGuard`: request bodies on JSON routes must be ``application/json`` (415 otherwise), on
  upload routes one of the route's declared media types; both refuse the content types a browser may
  send cross-origin without asking first (``text/plain``, forms). JSON bodies are bounded in keys and
  nesting depth by a scan of the raw bytes (413) before anything parses or validates them.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Callable, Iterable, Sequence
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger(__name__)

LOOPBACK_HOSTS = ("localhost", "127.0.0.1", "::1")
UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
UPLOAD_MEDIA_TYPES_KEY = "x-upload-media-types"  # a route's openapi_extra: it takes a raw body of these types
DEFAULT_PORTS = {"http": 80, "https": 443}  # the schemes of browser origins
MAX_ECHO_CHARS = 100  # of a refused header, in the message


def _echo(value: str) -> str:
    return repr(value if len(value) <= MAX_ECHO_CHARS else value[:MAX_ECHO_CHARS] + "...")


async def send_json(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


# --- Host -------------------------------------------------------------------------------------------


def host_name(header: str) -> str:
    """The host of a ``Host`` header, lower case, without port or brackets: ``[::1]:8000`` -> ``::1``."""
    value = header.strip().lower()
    if value.startswith("["):
        return value[1 : value.find("]")] if "]" in value else value
    if value.count(":") == 1:
        value = value.split(":", 1)[0]
    return value.rstrip(".")


class HostPolicy:
    """Allowed host names: exact names, ``*.example.com`` (any subdomain), or ``*`` (any host)."""

    def __init__(self, allowed: Iterable[str]) -> None:
        names = {a.strip().lower().rstrip(".") for a in allowed if a.strip()}
        self.any = "*" in names
        self.suffixes = tuple(n[1:] for n in names if n.startswith("*."))
        self.exact = frozenset(host_name(n) for n in names if not n.startswith("*"))

    def allows(self, header: str) -> bool:
        if self.any:
            return True
        name = host_name(header)
        return name in self.exact or name.endswith(self.suffixes)


def service_hosts(host: str, allowed_hosts: Sequence[str]) -> list[str]:
    """The names a request may give in ``Host``: loopback, the bind address, and ``allowed_hosts``."""
    return [*LOOPBACK_HOSTS, host, *allowed_hosts]


class TrustedHosts:
    """Refuses requests and WebSocket handshakes whose ``Host`` header names another host (400 with
    a message naming ``TRAJCAST_ALLOWED_HOSTS``). No ``Host`` at all (HTTP/1.0) is let through: no
    browser sends such a request."""

    def __init__(self, app: ASGIApp, policy: HostPolicy) -> None:
        self.app = app
        self.policy = policy

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket") or self.policy.any:
            await self.app(scope, receive, send)
            return
        host = Headers(scope=scope).get("host")
        if host is None or self.policy.allows(host):
            await self.app(scope, receive, send)
            return
        detail = f"Host header {_echo(host)} is not a name of this service; add it to TRAJCAST_ALLOWED_HOSTS"
        log.info("refused %s %s: %s", scope["type"], scope.get("path"), detail)
        if scope["type"] == "http":
            await send_json(send, 400, detail)
        else:  # before the handshake is accepted: the server answers 403
            await send({"type": "websocket.close", "code": 1008, "reason": "Host not allowed"})


# --- Origin -----------------------------------------------------------------------------------------


def normalize_origin(value: str) -> str | None:
    """``scheme://host[:port]`` in lower case, the scheme's default port left out; None if it is not
    such an origin (``null``, a path, no host)."""
    try:
        parts = urlsplit(value.strip())
        port = parts.port
    except ValueError:
        return None
    scheme = parts.scheme.lower()
    if scheme not in DEFAULT_PORTS or not parts.hostname or parts.path not in ("", "/") or parts.query or parts.fragment or parts.username:
        return None
    host = parts.hostname.lower()
    if ":" in host:
        host = f"[{host}]"
    return f"{scheme}://{host}" if port is None or port == DEFAULT_PORTS[scheme] else f"{scheme}://{host}:{port}"


class OriginPolicy:
    """Which browser origins may use the service: its own (``Origin`` equal to the request's own
    scheme and ``Host``), the configured ones, or any with ``*``."""

    def __init__(self, allowed: Iterable[str]) -> None:
        values = [a.strip() for a in allowed if a.strip()]
        self.any = "*" in values
        self.allowed = frozenset(o for o in (normalize_origin(v) for v in values if v != "*") if o is not None)

    def allows(self, origin: str, scheme: str, host: str | None) -> bool:
        if self.any:
            return True
        normal = normalize_origin(origin)
        if normal is None:
            return False
        if normal in self.allowed:
            return True
        if host is None:
            return False
        own = normalize_origin(f"{ {'ws': 'http', 'wss': 'https'}.get(scheme, scheme) }://{host.strip()}")
        return normal == own

    def refusal(self, origin: str) -> str:
        return f"Origin {_echo(origin)} is not allowed: only this service's own pages and TRAJCAST_ALLOWED_ORIGINS may"


# --- JSON shape ---------------------------------------------------------------------------------------

_QUOTE, _BACKSLASH, _COLON = ord('"'), ord("\\"), ord(":")
_BRACKET_STEP = np.zeros(256, np.int8)
_BRACKET_STEP[[ord("["), ord("{")]] = 1
_BRACKET_STEP[[ord("]"), ord("}")]] = -1


SCAN_CHUNK = 1 << 18  # bytes scanned at a time: an over-deep or over-keyed body stops the scan early


def _string_quotes(data: np.ndarray) -> np.ndarray:
    """Positions of the quotes that open or close JSON strings (not the escaped ones), in order."""
    quotes = np.flatnonzero(data == _QUOTE)
    slashes = np.flatnonzero(data == _BACKSLASH)
    if slashes.size == 0 or quotes.size == 0:
        return quotes
    # a character is escaped when an odd run of backslashes ends just before it
    starts = np.flatnonzero(np.r_[True, np.diff(slashes) != 1])
    ends = np.r_[starts[1:], slashes.size] - 1
    escaped = slashes[ends[(ends - starts) % 2 == 0]] + 1
    return quotes[~np.isin(quotes, escaped)]


def json_shape(body: bytes, max_keys: int, max_depth: int) -> tuple[int, int]:
    """(keys, depth) of a JSON text, counted on its bytes without parsing it: the colons and the
    bracket nesting outside strings; past a bound the count stops there (a lower bound, over the
    limit). A body with few colons and brackets in all is within both bounds at a glance. Invalid
    JSON gets some count; its parser says the rest."""
    colons = body.count(b":")
    opens = body.count(b"[") + body.count(b"{")
    if colons <= max_keys and opens <= max_depth:
        return colons, opens
    data = np.frombuffer(body, np.uint8)
    keys = depth = deepest = 0
    in_string = 0  # 1 inside a string at the start of the chunk
    start = 0
    while start < data.size:
        end = min(start + SCAN_CHUNK, data.size)
        while end < data.size and data[end - 1] == _BACKSLASH:  # no chunk ends inside a run of backslashes
            end += 1
        chunk = data[start:end]
        quotes = _string_quotes(chunk)

        def outside(positions: np.ndarray, quotes: np.ndarray = quotes, parity: int = in_string) -> np.ndarray:  # after an even number of string quotes
            return positions[(np.searchsorted(quotes, positions) + parity) % 2 == 0]

        if colons > max_keys:
            keys += int(outside(np.flatnonzero(chunk == _COLON)).size)
        steps = _BRACKET_STEP[chunk[outside(np.flatnonzero(_BRACKET_STEP[chunk]))]]
        if steps.size:
            levels = np.cumsum(steps, dtype=np.int64) + depth
            deepest = max(deepest, int(levels.max()))
            depth = int(levels[-1])
        in_string = (in_string + quotes.size) % 2
        if keys > max_keys or deepest > max_depth:
            break
        start = end
    return (keys if colons > max_keys else colons), deepest


# --- content types and bodies ---------------------------------------------------------------------------


def media_type(content_type: str | None) -> str:
    return content_type.split(";", 1)[0].strip().lower() if content_type else ""


def is_json_media(media: str) -> bool:
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


UploadRoute = tuple[str, re.Pattern[str], frozenset[str]]  # method, path, media types


def upload_routes(spec: dict[str, Any]) -> list[UploadRoute]:
    """The operations of an OpenAPI spec that take a raw body, with its media types (the route's
    ``openapi_extra``): read from the spec, which has every route's full path whatever the nesting
    of routers."""
    out = []
    for path, operations in spec.get("paths", {}).items():
        pattern = re.compile("^" + re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(path)) + "$")
        for method, op in operations.items():
            if isinstance(op, dict) and UPLOAD_MEDIA_TYPES_KEY in op:
                out.append((method.upper(), pattern, frozenset(t.lower() for t in op[UPLOAD_MEDIA_TYPES_KEY])))
    return out


class BodyGuard:
    """For POST / PUT / PATCH / DELETE: the ``Origin`` (403 from another site's page), then, with a
    body, its content type (415), then a JSON body's keys and depth (413). Inside the body size limit:
    a JSON body is read whole (at most ``max_request_bytes``), checked, and handed on unchanged."""

    def __init__(self, app: ASGIApp, origins: OriginPolicy, spec: Callable[[], dict[str, Any]], max_json_keys: int, max_json_depth: int) -> None:
        self.app = app
        self.origins = origins
        self.spec = spec
        self.uploads: list[UploadRoute] | None = None  # from the spec, on the first request with a body
        self.max_keys = max_json_keys
        self.max_depth = max_json_depth

    def _upload_types(self, scope: Scope) -> frozenset[str] | None:
        if self.uploads is None:
            self.uploads = upload_routes(self.spec())
        path = scope.get("path", "")
        return next((types for method, pattern, types in self.uploads if method == scope["method"] and pattern.match(path)), None)

    def _refusal(self, scope: Scope, headers: Headers, has_body: bool) -> tuple[int, str] | None:
        """(status, detail) for a request refused by its headers alone."""
        origin = headers.get("origin")
        if origin is not None and not self.origins.allows(origin, scope.get("scheme", "http"), headers.get("host")):
            return 403, f"{self.origins.refusal(origin)} send {scope['method']} requests"
        if not has_body:
            return None
        media = media_type(headers.get("content-type"))
        types = self._upload_types(scope)
        if types is not None and media not in types:
            return 415, f"Content-Type: send the file as {' or '.join(sorted(types))}, not {media or 'no content type'}"
        if types is None and not is_json_media(media):
            return 415, f"Content-Type: this route takes application/json, not {media or 'no content type'}"
        return None

    def _shape_refusal(self, body: bytes) -> str | None:
        keys, depth = json_shape(body, self.max_keys, self.max_depth)
        if keys > self.max_keys:
            return f"body: more than {self.max_keys} JSON keys (max_json_keys)"
        if depth > self.max_depth:
            return f"body: JSON nested more than {self.max_depth} deep (max_json_depth)"
        return None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in UNSAFE_METHODS:
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        has_body = headers.get("content-length", "0") != "0" or "transfer-encoding" in headers
        refusal = self._refusal(scope, headers, has_body)
        if refusal is not None:
            await send_json(send, *refusal)
            return
        if not has_body or not is_json_media(media_type(headers.get("content-type"))):  # no body, or an upload the route reads
            await self.app(scope, receive, send)
            return
        body = await _read_body(receive)
        if body is None:
            return  # the client left, or the size limit has answered
        problem = self._shape_refusal(body)
        if problem is not None:
            await send_json(send, 413, problem)
            return
        await self.app(scope, _replay(body, receive), send)


async def _read_body(receive: Receive) -> bytes | None:
    chunks: list[bytes] = []
    while True:
        message = await receive()
        if message["type"] != "http.request":
            return None
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return b"".join(chunks)


def _replay(body: bytes, receive: Receive) -> Receive:
    """A receive that gives ``body`` once, then whatever the server says (a disconnect)."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay
