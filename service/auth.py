"""Who may call the service: OAuth2 bearer JWTs (RS256) with ``trajcast.*`` scopes, and API keys for development.

Credentials (REST and WebSocket alike):

- ``Authorization: Bearer <jwt>``;
- ``?access_token=<jwt>`` in the query (browsers, WebSockets; RFC 6750 §2.3);
- a WebSocket's first message (``authenticate_websocket(ws, first_message_token=...)``);
- ``X-API-Key: <key>``: static keys from :class:`AuthConfig`, for development.

A token must be signed with RS256 by a key of the configured JWKS (a file read once, or a URL fetched
and cached by PyJWT's ``PyJWKClient``), carry ``exp``, the configured audience (``aud``) and, when one is
configured, the issuer (``iss``). Any other algorithm (``HS256`` with the public key as secret, ``none``)
is rejected before a key is looked up. Scopes come from the ``scope`` claim (space-separated, RFC 8693)
and from ``scp`` (a list or a string), unknown names are ignored.

Scopes are hierarchical: ``trajcast.admin`` ⊇ ``trajcast.write`` ⊇ ``trajcast.read``; a principal's
``scopes`` are the effective set (an admin token holds all three).

:class:`AuthMode` ``OFF`` (explicit only, for the local demo) lets every request through as the principal
``anonymous`` with all scopes; the authenticator logs a warning when it is built and
:meth:`Authenticator.describe` (for ``/healthz``) says so.

FastAPI: ``Annotated[Principal, Depends(require(Scope.WRITE))]``. The dependency is synchronous (it runs in
the thread pool, so a JWKS fetch never blocks the event loop) and raises :class:`AuthError` (401,
credentials missing or invalid), :class:`ForbiddenError` (403, scope missing) or
:class:`JwksUnavailableError` (503, the JWKS URL cannot be fetched, so no token can be checked); the
app's error handlers (:mod:`service.errors_http`) answer them, with the ``WWW-Authenticate`` of
:func:`www_authenticate`.
"""

import enum
import functools
import hashlib
import hmac
import json
import logging
import math
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Annotated, Any
from urllib.parse import urlparse

import jwt
from fastapi import Depends, Request, WebSocket
from fastapi.security import APIKeyHeader, APIKeyQuery, HTTPBearer
from fastapi.security.utils import get_authorization_scheme_param
from starlette.requests import HTTPConnection

from trajcast.errors import AuthError, ConfigError, ForbiddenError, UnavailableError

logger = logging.getLogger(__name__)

ALGORITHMS: tuple[str, ...] = ("RS256",)
API_KEY_HEADER = "X-API-Key"
ACCESS_TOKEN_QUERY = "access_token"
REALM = "trajcast"
MIN_API_KEY_LENGTH = 16
MAX_LEEWAY_S = 300.0
JWKS_RETRY_AFTER_S = 5


class Scope(enum.StrEnum):
    """OAuth2 scopes of the service (a ``str``: ``Scope.READ == "trajcast.read"``)."""

    READ = "trajcast.read"  # queries
    WRITE = "trajcast.write"  # plans, checks
    ADMIN = "trajcast.admin"  # fine-tuning, model activation


_IMPLIED: dict[Scope, frozenset[Scope]] = {
    Scope.READ: frozenset({Scope.READ}),
    Scope.WRITE: frozenset({Scope.WRITE, Scope.READ}),
    Scope.ADMIN: frozenset({Scope.ADMIN, Scope.WRITE, Scope.READ}),
}
ALL_SCOPES: frozenset[Scope] = frozenset(Scope)


def effective_scopes(granted: Iterable[Scope | str]) -> frozenset[Scope]:
    """The granted scopes with those they imply (admin ⊇ write ⊇ read). Raises ValueError for an unknown name."""
    out: set[Scope] = set()
    for scope in granted:
        out |= _IMPLIED[Scope(scope)]
    return frozenset(out)


class AuthMode(enum.StrEnum):
    """``JWT``: bearer tokens (when a JWKS is configured) and API keys (when configured). ``OFF``: no checks."""

    JWT = "jwt"
    OFF = "off"


class AuthMethod(enum.StrEnum):
    """How a principal was authenticated."""

    JWT = "jwt"
    API_KEY = "api-key"
    NONE = "none"


class AuthFailure(enum.StrEnum):
    """Why authentication failed: the ``reason`` of an :class:`AuthError` raised here."""

    MISSING = "missing_credentials"
    AMBIGUOUS = "ambiguous_credentials"
    MALFORMED = "malformed_token"
    BAD_ALGORITHM = "bad_algorithm"
    UNKNOWN_KEY = "unknown_key"
    BAD_SIGNATURE = "bad_signature"
    EXPIRED = "expired"
    NOT_YET_VALID = "not_yet_valid"
    WRONG_AUDIENCE = "wrong_audience"
    WRONG_ISSUER = "wrong_issuer"
    MISSING_CLAIM = "missing_claim"
    INVALID_TOKEN = "invalid_token"
    TOKENS_NOT_ACCEPTED = "tokens_not_accepted"
    BAD_API_KEY = "bad_api_key"
    JWKS_UNAVAILABLE = "jwks_unavailable"


class JwksUnavailableError(UnavailableError, AuthError):
    """The JWKS URL cannot be fetched, so no token can be checked now (HTTP 503, Retry-After)."""

    retry_after_s = JWKS_RETRY_AFTER_S


@dataclass(frozen=True)
class Principal:
    """An authenticated caller. ``scopes`` is normalised to the effective set (implied scopes added)."""

    subject: str
    scopes: frozenset[Scope]
    method: AuthMethod
    expires_at: float | None = None  # the token's exp (Unix seconds); None for API keys and OFF

    def __post_init__(self) -> None:
        object.__setattr__(self, "scopes", effective_scopes(self.scopes))
        object.__setattr__(self, "method", AuthMethod(self.method))

    def has(self, scope: Scope) -> bool:
        return Scope(scope) in self.scopes

    def require(self, scope: Scope) -> None:
        """Raise ForbiddenError naming the scope unless the principal holds it (or one implying it)."""
        scope = Scope(scope)
        if scope not in self.scopes:
            raise ForbiddenError(f"missing scope {scope.value}", scope=scope.value)


ANONYMOUS = Principal(subject="anonymous", scopes=ALL_SCOPES, method=AuthMethod.NONE)


def _positive_finite(name: str, value: float, *, allow_zero: bool = False, upper: float = math.inf) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{name} {value!r}: not a number") from err
    low_ok = number >= 0.0 if allow_zero else number > 0.0
    if not (math.isfinite(number) and low_ok and number <= upper):
        bound = ">= 0" if allow_zero else "> 0"
        limit = f" and <= {upper:g}" if math.isfinite(upper) else ""
        raise ConfigError(f"{name} {value!r}: must be finite, {bound}{limit}")
    return number


def _normalise_api_keys(api_keys: Mapping[str, Iterable[Scope | str]]) -> Mapping[str, frozenset[Scope]]:
    if not isinstance(api_keys, Mapping):
        raise ConfigError("api_keys: expected a mapping of key -> scopes")
    out: dict[str, frozenset[Scope]] = {}
    for index, (key, scopes) in enumerate(api_keys.items()):
        # the key itself is never put in a message
        if not isinstance(key, str) or len(key) < MIN_API_KEY_LENGTH or key != key.strip():
            raise ConfigError(f"api_keys (key #{index + 1}): a key must be a string of at least {MIN_API_KEY_LENGTH} characters without surrounding blanks")
        names = [scopes] if isinstance(scopes, str) else scopes
        try:
            granted = frozenset(Scope(name) for name in names)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"api_keys (key #{index + 1}): scopes {scopes!r} must be among {', '.join(s.value for s in Scope)}") from err
        if not granted:
            raise ConfigError(f"api_keys (key #{index + 1}): at least one scope is needed")
        out[key] = granted
    return MappingProxyType(out)


@dataclass(frozen=True)
class AuthConfig:
    """Authentication settings, checked at construction (ConfigError naming the field).

    In JWT mode at least one credential source is needed: a JWKS (``jwks_file`` or ``jwks_url``, not
    both; then ``audience`` is required) and/or ``api_keys``. ``OFF`` must be chosen explicitly.
    """

    mode: AuthMode
    jwks_file: Path | None = None
    jwks_url: str | None = None
    audience: str | None = None
    issuer: str | None = None
    leeway_s: float = 30.0
    api_keys: Mapping[str, frozenset[Scope]] = field(default_factory=dict, repr=False)
    jwks_timeout_s: float = 5.0
    jwks_lifespan_s: float = 300.0
    jwks_refresh_cooldown_s: float = 30.0  # least time between forced JWKS refreshes for an unknown kid
    algorithms: tuple[str, ...] = field(default=ALGORITHMS, init=False)

    def __post_init__(self) -> None:
        try:
            mode = AuthMode(self.mode)
        except ValueError as err:
            raise ConfigError(f"mode {self.mode!r}: expected one of {', '.join(m.value for m in AuthMode)}") from err
        object.__setattr__(self, "mode", mode)
        if self.jwks_file is not None:
            object.__setattr__(self, "jwks_file", Path(self.jwks_file))
        if self.jwks_file is not None and self.jwks_url is not None:
            raise ConfigError("jwks_file, jwks_url: give one JWKS source, not both")
        if self.jwks_url is not None:
            parsed = urlparse(str(self.jwks_url))
            if parsed.scheme not in ("http", "https") or not parsed.netloc:
                raise ConfigError(f"jwks_url {self.jwks_url!r}: must be an http(s) URL")
        for name in ("audience", "issuer"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or not value.strip()):
                raise ConfigError(f"{name} {value!r}: must be a non-empty string")
        object.__setattr__(self, "leeway_s", _positive_finite("leeway_s", self.leeway_s, allow_zero=True, upper=MAX_LEEWAY_S))
        object.__setattr__(self, "jwks_timeout_s", _positive_finite("jwks_timeout_s", self.jwks_timeout_s))
        object.__setattr__(self, "jwks_lifespan_s", _positive_finite("jwks_lifespan_s", self.jwks_lifespan_s))
        object.__setattr__(self, "jwks_refresh_cooldown_s", _positive_finite("jwks_refresh_cooldown_s", self.jwks_refresh_cooldown_s, allow_zero=True))
        object.__setattr__(self, "api_keys", _normalise_api_keys(self.api_keys))
        if mode is AuthMode.JWT:
            if not self.has_jwks and not self.api_keys:
                raise ConfigError("mode jwt: needs jwks_file or jwks_url (or api_keys for development); choose mode off explicitly to disable authentication")
            if self.has_jwks and self.audience is None:
                raise ConfigError("audience: required in mode jwt when tokens are accepted (jwks_file or jwks_url is set)")

    @property
    def has_jwks(self) -> bool:
        return self.jwks_file is not None or self.jwks_url is not None


def _usable(key: jwt.PyJWK) -> bool:
    """An RSA key for RS256 signatures (``use`` absent or ``sig``)."""
    return key.key_type == "RSA" and key.algorithm_name in ALGORITHMS and key.public_key_use in (None, "sig")


def _load_jwks_file(path: Path) -> tuple[jwt.PyJWK, ...]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"jwks_file {path}: cannot read: {err.strerror or err}") from err
    try:
        data = json.loads(text)
    except ValueError as err:
        raise ConfigError(f"jwks_file {path}: not JSON: {err}") from err
    if not isinstance(data, dict) or not isinstance(data.get("keys"), list):
        raise ConfigError(f"jwks_file {path}: expected a JWK Set, an object with a 'keys' list")
    try:
        key_set = jwt.PyJWKSet.from_dict(data)
    except jwt.PyJWTError as err:
        raise ConfigError(f"jwks_file {path}: {err}") from err
    keys = tuple(key for key in key_set.keys if _usable(key))
    if not keys:
        raise ConfigError(f"jwks_file {path}: no RSA signing key (kty RSA, alg RS256 or none, use sig or none)")
    kids = [key.key_id for key in keys]
    duplicates = sorted({kid for kid in kids if kid is not None and kids.count(kid) > 1})
    if duplicates:
        raise ConfigError(f"jwks_file {path}: duplicate kid {', '.join(duplicates)}")
    return keys


# jwt exception -> (reason, message prefix); the first match wins, so subclasses come first
_JWT_ERRORS: tuple[tuple[type[Exception], AuthFailure, str], ...] = (
    (jwt.ExpiredSignatureError, AuthFailure.EXPIRED, "token expired"),
    (jwt.ImmatureSignatureError, AuthFailure.NOT_YET_VALID, "token not yet valid"),
    (jwt.InvalidAudienceError, AuthFailure.WRONG_AUDIENCE, "wrong audience"),
    (jwt.InvalidIssuerError, AuthFailure.WRONG_ISSUER, "wrong issuer"),
    (jwt.MissingRequiredClaimError, AuthFailure.MISSING_CLAIM, "missing claim"),
    (jwt.InvalidAlgorithmError, AuthFailure.BAD_ALGORITHM, "algorithm not accepted"),
    (jwt.InvalidSignatureError, AuthFailure.BAD_SIGNATURE, "bad signature"),
    (jwt.DecodeError, AuthFailure.MALFORMED, "malformed token"),
    (jwt.InvalidKeyError, AuthFailure.UNKNOWN_KEY, "signing key rejected"),
    (jwt.PyJWTError, AuthFailure.INVALID_TOKEN, "invalid token"),
)

# what fetching a JWKS URL can raise besides a missing kid (PyJWKClient does not wrap every read error)
_FETCH_ERRORS: tuple[type[Exception], ...] = (jwt.PyJWKClientError, jwt.PyJWKSetError, jwt.PyJWKError, OSError, ValueError)


def _token_scopes(claims: Mapping[str, Any]) -> frozenset[Scope]:
    names: list[str] = []
    for claim in ("scope", "scp"):
        value = claims.get(claim)
        if isinstance(value, str):
            names.extend(value.split())
        elif isinstance(value, list):
            names.extend(item for item in value if isinstance(item, str))
    known = {scope.value: scope for scope in Scope}
    return frozenset(known[name] for name in names if name in known)


class Authenticator:
    """Checks credentials against an :class:`AuthConfig`. Thread-safe; build one per process."""

    def __init__(self, config: AuthConfig) -> None:
        self.config = config
        self._file_keys: tuple[jwt.PyJWK, ...] = ()
        self._client: jwt.PyJWKClient | None = None
        self._lock = threading.Lock()
        # (sha256 of the key, scopes, subject): compared digest to digest, in constant time
        digests = {key: hashlib.sha256(key.encode("utf-8", "surrogatepass")) for key in config.api_keys}
        self._api_keys: tuple[tuple[bytes, frozenset[Scope], str], ...] = tuple(
            (digests[key].digest(), scopes, f"api-key:{digests[key].hexdigest()[:8]}") for key, scopes in config.api_keys.items()
        )
        if config.mode is AuthMode.OFF:
            ignored = [name for name in ("jwks_file", "jwks_url", "audience", "issuer", "api_keys") if getattr(config, name)]
            logger.warning(
                "authentication is OFF: every request is allowed as 'anonymous' with all scopes (local demo only)%s",
                f"; ignored: {', '.join(ignored)}" if ignored else "",
            )
            return
        if config.jwks_file is not None:
            self._file_keys = _load_jwks_file(config.jwks_file)
        elif config.jwks_url is not None:
            try:
                self._client = jwt.PyJWKClient(
                    config.jwks_url,
                    # no per-kid LRU (it never expires, so a key removed from the JWKS would stay trusted);
                    # the whole set is cached for jwks_lifespan_s instead
                    cache_keys=False,
                    cache_jwk_set=True,
                    lifespan=config.jwks_lifespan_s,
                    timeout=config.jwks_timeout_s,
                    cooldown_duration=config.jwks_refresh_cooldown_s,
                )
            except jwt.PyJWKClientError as err:
                raise ConfigError(f"jwks_url {config.jwks_url!r}: {err}") from err
        logger.info("authentication: %s", self.describe())

    @property
    def enabled(self) -> bool:
        return self.config.mode is not AuthMode.OFF

    def describe(self) -> dict[str, Any]:
        """What ``/healthz`` and the start-up log show (no secrets)."""
        if not self.enabled:
            return {"mode": AuthMode.OFF.value, "enabled": False, "warning": "authentication is disabled: every request is allowed with all scopes"}
        methods = ([AuthMethod.JWT.value] if self.config.has_jwks else []) + ([AuthMethod.API_KEY.value] if self._api_keys else [])
        return {
            "mode": self.config.mode.value,
            "enabled": True,
            "methods": methods,
            "jwks": "file" if self.config.jwks_file is not None else "url" if self.config.jwks_url is not None else None,
            "audience": self.config.audience,
            "issuer": self.config.issuer,
        }

    def authenticate(self, token: str | None = None, api_key: str | None = None) -> Principal:
        """The principal for a bearer token or an API key (one of them). Raises AuthError (``reason``: AuthFailure)."""
        if not self.enabled:
            return ANONYMOUS
        token = token or None
        api_key = api_key or None
        if token is not None and api_key is not None:
            raise AuthError("send either a bearer token or an API key, not both", reason=AuthFailure.AMBIGUOUS)
        if token is not None:
            return self._verify_token(token)
        if api_key is not None:
            return self._check_api_key(api_key)
        raise AuthError(f"missing credentials: send 'Authorization: Bearer <token>' or '{API_KEY_HEADER}: <key>'", reason=AuthFailure.MISSING)

    def _check_api_key(self, api_key: str) -> Principal:
        digest = hashlib.sha256(api_key.encode("utf-8", "surrogatepass")).digest()
        match: tuple[frozenset[Scope], str] | None = None
        for known, scopes, subject in self._api_keys:  # every key compared, whatever matches
            if hmac.compare_digest(digest, known) and match is None:
                match = (scopes, subject)
        if match is None:
            raise AuthError("invalid API key", reason=AuthFailure.BAD_API_KEY)
        return Principal(subject=match[1], scopes=match[0], method=AuthMethod.API_KEY)

    def _verify_token(self, token: str) -> Principal:
        if not self.config.has_jwks:
            raise AuthError("bearer tokens are not accepted: no JWKS is configured (use an API key)", reason=AuthFailure.TOKENS_NOT_ACCEPTED)
        try:
            header = jwt.get_unverified_header(token)
        except jwt.PyJWTError as err:
            raise AuthError(f"malformed token: {err}", reason=AuthFailure.MALFORMED) from err
        alg = header.get("alg")
        if alg not in ALGORITHMS:
            raise AuthError(f"token algorithm {alg!r} is not accepted (only {', '.join(ALGORITHMS)})", reason=AuthFailure.BAD_ALGORITHM)
        kid = header.get("kid")
        if kid is not None and not isinstance(kid, str):
            raise AuthError("malformed token: kid must be a string", reason=AuthFailure.MALFORMED)
        key = self._file_key(kid) if self._client is None else self._url_key(kid)
        required = ["exp", "aud"] + (["iss"] if self.config.issuer is not None else [])
        try:
            claims = jwt.decode(
                token,
                key=key,
                algorithms=list(ALGORITHMS),
                audience=self.config.audience,
                issuer=self.config.issuer,
                leeway=self.config.leeway_s,
                options={"require": required, "enforce_minimum_key_length": True},
            )
        except jwt.PyJWTError as err:
            reason, prefix = next((r, p) for cls, r, p in _JWT_ERRORS if isinstance(err, cls))
            raise AuthError(f"{prefix}: {err}", reason=reason) from err
        subject = next((claims[c] for c in ("sub", "client_id", "azp") if isinstance(claims.get(c), str) and claims[c]), None)
        if subject is None:
            raise AuthError("missing claim: the token has no 'sub' (nor 'client_id' / 'azp')", reason=AuthFailure.MISSING_CLAIM)
        exp = claims.get("exp")
        return Principal(subject=subject, scopes=_token_scopes(claims), method=AuthMethod.JWT, expires_at=float(exp) if isinstance(exp, int | float) else None)

    def _file_key(self, kid: str | None) -> jwt.PyJWK:
        if kid is None:
            if len(self._file_keys) == 1:
                return self._file_keys[0]
            raise AuthError("unknown signing key: the token has no kid and the JWKS holds several keys", reason=AuthFailure.UNKNOWN_KEY)
        for key in self._file_keys:
            if key.key_id == kid:
                return key
        raise AuthError(f"unknown signing key (kid {kid!r})", reason=AuthFailure.UNKNOWN_KEY)

    def _jwks_unavailable(self, err: Exception) -> JwksUnavailableError:
        logger.warning("cannot fetch JWKS from %s: %s: %s", self.config.jwks_url, type(err).__name__, err)
        return JwksUnavailableError("cannot fetch JWKS: the token cannot be checked now, retry later", reason=AuthFailure.JWKS_UNAVAILABLE)

    def _url_key(self, kid: str | None) -> jwt.PyJWK:
        client = self._client
        assert client is not None
        if kid is None:
            raise AuthError("unknown signing key: the token has no kid", reason=AuthFailure.UNKNOWN_KEY)
        with self._lock:  # one fetch at a time when the cached set expires
            try:
                found = next((key for key in client.get_signing_keys() if key.key_id == kid), None)
            except _FETCH_ERRORS as err:
                raise self._jwks_unavailable(err) from err
            if found is None:
                try:  # one forced refresh (a rotated key), at most once per cooldown
                    found = client.get_signing_key(kid)
                except jwt.PyJWKClientConnectionError as err:
                    raise self._jwks_unavailable(err) from err
                except jwt.PyJWKClientError as err:
                    raise AuthError(f"unknown signing key (kid {kid!r})", reason=AuthFailure.UNKNOWN_KEY) from err
                except _FETCH_ERRORS as err:
                    raise self._jwks_unavailable(err) from err
        if not _usable(found):
            raise AuthError(f"unknown signing key (kid {kid!r} is not an RS256 signing key)", reason=AuthFailure.UNKNOWN_KEY)
        return found


# ---------------------------------------------------------------------------------------------- FastAPI

AuthenticatorGetter = Callable[[HTTPConnection], Authenticator]

# declared for OpenAPI (Swagger's "Authorize"); the values are read by credentials_from()
_BEARER = HTTPBearer(auto_error=False, description="OAuth2 access token: a JWT signed with RS256, scopes trajcast.read / write / admin")
_API_KEY = APIKeyHeader(name=API_KEY_HEADER, auto_error=False, description="static API key (development)")
_QUERY_TOKEN = APIKeyQuery(name=ACCESS_TOKEN_QUERY, auto_error=False, description="access token in the query (browsers, WebSockets)")


def _openapi_schemes(
    _bearer: Annotated[Any, Depends(_BEARER)],
    _api_key: Annotated[str | None, Depends(_API_KEY)],
    _query: Annotated[str | None, Depends(_QUERY_TOKEN)],
) -> None:
    return None


def authenticator_from_state(conn: HTTPConnection) -> Authenticator:
    """The default getter: ``app.state.authenticator``."""
    authenticator = getattr(conn.app.state, "authenticator", None)
    if not isinstance(authenticator, Authenticator):
        raise RuntimeError("app.state.authenticator is not set to an Authenticator (set it when the app is built)")
    return authenticator


def credentials_from(conn: HTTPConnection, first_message_token: str | None = None) -> tuple[str | None, str | None]:
    """(bearer token, API key) of a request or WebSocket. A token in more than one place is an AuthError."""
    tokens: list[str] = []
    header = conn.headers.get("authorization")
    if header is not None:
        scheme, value = get_authorization_scheme_param(header)
        if scheme.lower() != "bearer" or not value:
            raise AuthError("the Authorization header must be 'Bearer <token>'", reason=AuthFailure.MALFORMED)
        tokens.append(value)
    tokens.extend(value for value in conn.query_params.getlist(ACCESS_TOKEN_QUERY) if value)
    if first_message_token:
        tokens.append(first_message_token)
    if len(tokens) > 1:
        raise AuthError("send the access token in one place only (Authorization header, access_token query or first message)", reason=AuthFailure.AMBIGUOUS)
    return (tokens[0] if tokens else None), (conn.headers.get(API_KEY_HEADER) or None)


def authenticate_connection(authenticator: Authenticator, conn: HTTPConnection, first_message_token: str | None = None) -> Principal:
    """The principal of a request or WebSocket (OFF: ``anonymous`` without looking at credentials)."""
    if not authenticator.enabled:
        return ANONYMOUS
    token, api_key = credentials_from(conn, first_message_token)
    return authenticator.authenticate(token, api_key)


def www_authenticate(err: AuthError | ForbiddenError) -> str:
    """The ``WWW-Authenticate`` challenge of RFC 6750 for a 401 or 403."""
    if isinstance(err, ForbiddenError):
        return f'Bearer realm="{REALM}", error="insufficient_scope", scope="{err.scope or ""}"'
    if err.reason == AuthFailure.MISSING:
        return f'Bearer realm="{REALM}"'
    if err.reason == AuthFailure.AMBIGUOUS:
        return f'Bearer realm="{REALM}", error="invalid_request"'
    return f'Bearer realm="{REALM}", error="invalid_token"'


@functools.cache
def require(scope: Scope, get_authenticator: AuthenticatorGetter | None = None) -> Callable[..., Principal]:
    """A FastAPI dependency giving the :class:`Principal` if it holds ``scope`` (AuthError, ForbiddenError otherwise).

    The same arguments give the same dependency, so FastAPI runs it once per request however often it is used.
    """
    scope = Scope(scope)
    getter = get_authenticator or authenticator_from_state

    def dependency(request: Request, _schemes: Annotated[None, Depends(_openapi_schemes)]) -> Principal:
        principal = authenticate_connection(getter(request), request)
        principal.require(scope)
        return principal

    dependency.__name__ = dependency.__qualname__ = f"require_{scope.name.lower()}"
    return dependency


def authenticate_websocket(
    websocket: WebSocket,
    first_message_token: str | None = None,
    *,
    scope: Scope | None = None,
    get_authenticator: AuthenticatorGetter | None = None,
) -> Principal:
    """The principal of a WebSocket: token in the first message, ``?access_token=``, an ``Authorization`` or
    ``X-API-Key`` header. Raises AuthError, or ForbiddenError when ``scope`` is given and missing; the caller
    closes the socket (code 1008, policy violation). Blocking when the JWKS must be fetched: call it with
    ``starlette.concurrency.run_in_threadpool`` from async code if a JWKS URL is configured.
    """
    principal = authenticate_connection((get_authenticator or authenticator_from_state)(websocket), websocket, first_message_token)
    if scope is not None:
        principal.require(scope)
    return principal
