"""service.auth: RS256 bearer tokens against a JWKS (file and a real local URL), API keys, scopes, AuthMode.OFF,
config validation, and the FastAPI dependency over real HTTP (uvicorn in a thread, httpx)."""

import base64
import contextlib
import hashlib
import hmac
import json
import logging
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Annotated, Any

import httpx
import jwt
import pytest
import uvicorn
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from fastapi import Depends, FastAPI, WebSocket
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from service.auth import (
    ALL_SCOPES,
    ANONYMOUS,
    AuthConfig,
    Authenticator,
    AuthenticatorGetter,
    AuthFailure,
    AuthMethod,
    AuthMode,
    Principal,
    Scope,
    authenticate_websocket,
    require,
)
from service.errors_http import add_error_handlers
from trajcast.errors import AuthError, ConfigError, ForbiddenError

AUDIENCE = "trajcast-api"
ISSUER = "https://idp.example.test/"
DEV_KEY = "dev-key-0123456789abcdef"
READ_KEY = "read-key-0123456789abcdef"


# ------------------------------------------------------------------------------------------- key helpers


@dataclass(frozen=True)
class KeyPair:
    kid: str
    private_pem: bytes
    public_pem: bytes
    jwk: dict[str, Any]


def make_key(kid: str, bits: int = 2048) -> KeyPair:
    private = rsa.generate_private_key(public_exponent=65537, key_size=bits)
    public = private.public_key()
    jwk = jwt.algorithms.RSAAlgorithm.to_jwk(public, as_dict=True)
    jwk.update(kid=kid, use="sig", alg="RS256")
    return KeyPair(
        kid=kid,
        private_pem=private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()),
        public_pem=public.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo),
        jwk=jwk,
    )


def jwks(*keys: KeyPair) -> dict[str, Any]:
    return {"keys": [key.jwk for key in keys]}


def claims(**overrides: Any) -> dict[str, Any]:
    now = int(time.time())
    out: dict[str, Any] = {"sub": "pilot-7", "aud": AUDIENCE, "iss": ISSUER, "iat": now, "exp": now + 300, "scope": "trajcast.read"}
    out.update(overrides)
    return {k: v for k, v in out.items() if v is not None}  # None drops a claim


def token(key: KeyPair, kid: str | None = "same", **overrides: Any) -> str:
    headers = {} if kid is None else {"kid": key.kid if kid == "same" else kid}
    return jwt.encode(claims(**overrides), key.private_pem, algorithm="RS256", headers=headers)


def b64url(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def forged(header: dict[str, Any], payload: dict[str, Any], signature: Callable[[bytes], bytes]) -> str:
    """A JWT assembled by hand (PyJWT refuses to make the malicious ones)."""
    signing_input = f"{b64url(json.dumps(header).encode())}.{b64url(json.dumps(payload).encode())}"
    return f"{signing_input}.{b64url(signature(signing_input.encode()))}"


def reason_of(authenticator: Authenticator, tok: str | None = None, api_key: str | None = None) -> AuthFailure:
    with pytest.raises(AuthError) as info:
        authenticator.authenticate(tok, api_key)
    return info.value.reason


@pytest.fixture(scope="module")
def key_a() -> KeyPair:
    return make_key("k1")


@pytest.fixture(scope="module")
def key_other() -> KeyPair:
    """Not in any JWKS, kid k2."""
    return make_key("k2")


@pytest.fixture(scope="module")
def key_a_impostor() -> KeyPair:
    """Same kid as key_a, another key."""
    return make_key("k1")


@pytest.fixture(scope="module")
def jwks_file(tmp_path_factory: pytest.TempPathFactory, key_a: KeyPair) -> Path:
    path = tmp_path_factory.mktemp("jwks") / "jwks.json"
    path.write_text(json.dumps(jwks(key_a)))
    return path


@pytest.fixture(scope="module")
def auth(jwks_file: Path) -> Authenticator:
    return Authenticator(
        AuthConfig(
            mode=AuthMode.JWT,
            jwks_file=jwks_file,
            audience=AUDIENCE,
            issuer=ISSUER,
            api_keys={DEV_KEY: frozenset({Scope.WRITE}), READ_KEY: frozenset({Scope.READ})},
        )
    )


# ------------------------------------------------------------------------------------------- tokens


def test_valid_token_gives_its_subject_and_scopes(auth: Authenticator, key_a: KeyPair) -> None:
    exp = int(time.time()) + 120
    principal = auth.authenticate(token(key_a, scope="trajcast.read trajcast.write", exp=exp))
    assert principal.subject == "pilot-7"
    assert principal.method is AuthMethod.JWT
    assert principal.scopes == {Scope.READ, Scope.WRITE}
    assert principal.expires_at == exp


def test_scp_list_and_unknown_scopes(auth: Authenticator, key_a: KeyPair) -> None:
    assert auth.authenticate(token(key_a, scope=None, scp=["trajcast.admin", "openid"])).scopes == ALL_SCOPES
    assert auth.authenticate(token(key_a, scope="openid profile")).scopes == frozenset()
    assert auth.authenticate(token(key_a, scope="openid", scp="trajcast.write")).scopes == {Scope.WRITE, Scope.READ}


def test_token_without_kid_uses_the_only_key(auth: Authenticator, key_a: KeyPair) -> None:
    assert auth.authenticate(token(key_a, kid=None)).subject == "pilot-7"


@pytest.mark.parametrize(
    ("granted", "allowed", "denied"),
    [
        ({Scope.ADMIN}, {Scope.ADMIN, Scope.WRITE, Scope.READ}, set()),
        ({Scope.WRITE}, {Scope.WRITE, Scope.READ}, {Scope.ADMIN}),
        ({Scope.READ}, {Scope.READ}, {Scope.WRITE, Scope.ADMIN}),
        (set(), set(), {Scope.READ, Scope.WRITE, Scope.ADMIN}),
    ],
)
def test_scope_hierarchy(granted: set[Scope], allowed: set[Scope], denied: set[Scope]) -> None:
    principal = Principal(subject="x", scopes=frozenset(granted), method=AuthMethod.JWT)
    assert principal.scopes == allowed
    for scope in allowed:
        assert principal.has(scope)
        principal.require(scope)
    for scope in denied:
        assert not principal.has(scope)
        with pytest.raises(ForbiddenError, match=f"missing scope {scope.value}") as info:
            principal.require(scope)
        assert info.value.scope == scope.value


def test_expired_token_and_leeway(auth: Authenticator, key_a: KeyPair) -> None:
    now = int(time.time())
    with pytest.raises(AuthError, match="expired") as info:
        auth.authenticate(token(key_a, exp=now - 120))
    assert info.value.reason is AuthFailure.EXPIRED
    # 10 s past exp is within the 30 s leeway
    assert auth.authenticate(token(key_a, exp=now - 10)).subject == "pilot-7"


def test_not_yet_valid(auth: Authenticator, key_a: KeyPair) -> None:
    assert reason_of(auth, token(key_a, nbf=int(time.time()) + 600)) is AuthFailure.NOT_YET_VALID
    assert auth.authenticate(token(key_a, nbf=int(time.time()) + 5)).subject == "pilot-7"  # leeway


def test_wrong_or_missing_audience(auth: Authenticator, key_a: KeyPair) -> None:
    assert reason_of(auth, token(key_a, aud="someone-else")) is AuthFailure.WRONG_AUDIENCE
    assert reason_of(auth, token(key_a, aud=None)) is AuthFailure.MISSING_CLAIM


def test_wrong_or_missing_issuer(auth: Authenticator, key_a: KeyPair) -> None:
    assert reason_of(auth, token(key_a, iss="https://evil.example.test/")) is AuthFailure.WRONG_ISSUER
    assert reason_of(auth, token(key_a, iss=None)) is AuthFailure.MISSING_CLAIM


def test_missing_exp_or_subject(auth: Authenticator, key_a: KeyPair) -> None:
    with pytest.raises(AuthError, match="exp") as info:
        auth.authenticate(token(key_a, exp=None))
    assert info.value.reason is AuthFailure.MISSING_CLAIM
    with pytest.raises(AuthError, match="sub") as info:
        auth.authenticate(token(key_a, sub=None))
    assert info.value.reason is AuthFailure.MISSING_CLAIM
    assert auth.authenticate(token(key_a, sub=None, client_id="uav-planner")).subject == "uav-planner"


def test_signed_by_another_key(auth: Authenticator, key_other: KeyPair, key_a_impostor: KeyPair) -> None:
    with pytest.raises(AuthError, match="'k2'") as info:
        auth.authenticate(token(key_other))
    assert info.value.reason is AuthFailure.UNKNOWN_KEY
    assert reason_of(auth, token(key_a_impostor)) is AuthFailure.BAD_SIGNATURE  # kid k1, not k1's key


def test_tampered_payload(auth: Authenticator, key_a: KeyPair) -> None:
    header, _, signature = token(key_a).split(".")
    payload = b64url(json.dumps(claims(scope="trajcast.admin")).encode())
    assert reason_of(auth, f"{header}.{payload}.{signature}") is AuthFailure.BAD_SIGNATURE


def test_hs256_with_the_public_key_as_secret_is_rejected(auth: Authenticator, key_a: KeyPair) -> None:
    for secret in (key_a.public_pem, json.dumps(key_a.jwk).encode()):
        header = {"alg": "HS256", "typ": "JWT", "kid": key_a.kid}
        tok = forged(header, claims(scope="trajcast.admin"), lambda data, s=secret: hmac.new(s, data, hashlib.sha256).digest())
        with pytest.raises(AuthError, match="HS256") as info:
            auth.authenticate(tok)
        assert info.value.reason is AuthFailure.BAD_ALGORITHM


@pytest.mark.parametrize("alg", ["none", "None", "NONE", "RS512", "PS256", "ES256", None])
def test_other_algorithms_are_rejected(auth: Authenticator, key_a: KeyPair, alg: str | None) -> None:
    header = {"typ": "JWT", "kid": key_a.kid} | ({} if alg is None else {"alg": alg})
    tok = forged(header, claims(scope="trajcast.admin"), lambda _data: b"")
    assert reason_of(auth, tok) is AuthFailure.BAD_ALGORITHM
    assert reason_of(auth, tok.rsplit(".", 1)[0] + ".") is AuthFailure.BAD_ALGORITHM


@pytest.mark.parametrize("garbage", ["garbage", "a.b.c", "...", "eyJhbGciOiJSUzI1NiJ9", "Bearer x.y.z", "é.ü.ß", "e30.e30.e30"])
def test_garbage_tokens(auth: Authenticator, garbage: str) -> None:
    assert reason_of(auth, garbage) in (AuthFailure.MALFORMED, AuthFailure.BAD_ALGORITHM)


def test_missing_and_ambiguous_credentials(auth: Authenticator, key_a: KeyPair) -> None:
    assert reason_of(auth) is AuthFailure.MISSING
    assert reason_of(auth, "", "") is AuthFailure.MISSING
    assert reason_of(auth, token(key_a), DEV_KEY) is AuthFailure.AMBIGUOUS


@pytest.mark.filterwarnings("ignore::jwt.warnings.InsecureKeyLengthWarning")  # from signing the test token
def test_weak_signing_key_is_rejected(tmp_path: Path) -> None:
    weak = make_key("weak", bits=1024)
    path = tmp_path / "jwks.json"
    path.write_text(json.dumps(jwks(weak)))
    authenticator = Authenticator(AuthConfig(mode=AuthMode.JWT, jwks_file=path, audience=AUDIENCE))
    with pytest.raises(AuthError, match="key") as info:
        authenticator.authenticate(token(weak))
    assert info.value.reason is AuthFailure.UNKNOWN_KEY


def test_several_keys_in_the_file(tmp_path: Path, key_a: KeyPair, key_other: KeyPair) -> None:
    path = tmp_path / "jwks.json"
    path.write_text(json.dumps(jwks(key_a, key_other)))
    authenticator = Authenticator(AuthConfig(mode=AuthMode.JWT, jwks_file=path, audience=AUDIENCE))
    assert authenticator.authenticate(token(key_other)).subject == "pilot-7"
    assert authenticator.authenticate(token(key_a)).subject == "pilot-7"
    assert reason_of(authenticator, token(key_a, kid=None)) is AuthFailure.UNKNOWN_KEY  # which one?


# ------------------------------------------------------------------------------------------- API keys, OFF


def test_api_keys(auth: Authenticator) -> None:
    principal = auth.authenticate(api_key=DEV_KEY)
    assert principal.method is AuthMethod.API_KEY
    assert principal.scopes == {Scope.WRITE, Scope.READ}
    assert DEV_KEY not in principal.subject
    assert principal.subject.startswith("api-key:")
    assert auth.authenticate(api_key=READ_KEY).scopes == {Scope.READ}
    assert auth.authenticate(api_key=READ_KEY).subject != principal.subject
    for wrong in (DEV_KEY[:-1], DEV_KEY + "x", DEV_KEY.upper(), "x", "é" * 20):
        assert reason_of(auth, None, wrong) is AuthFailure.BAD_API_KEY


def test_api_keys_only_rejects_tokens(key_a: KeyPair) -> None:
    authenticator = Authenticator(AuthConfig(mode=AuthMode.JWT, api_keys={DEV_KEY: frozenset({Scope.READ})}))
    assert authenticator.authenticate(api_key=DEV_KEY).scopes == {Scope.READ}
    assert reason_of(authenticator, token(key_a)) is AuthFailure.TOKENS_NOT_ACCEPTED
    assert authenticator.describe()["methods"] == ["api-key"]


def test_auth_off_allows_everything_and_says_so(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="service.auth"):
        authenticator = Authenticator(AuthConfig(mode=AuthMode.OFF))
    assert any("authentication is OFF" in record.getMessage() for record in caplog.records)
    for args in ((None, None), ("garbage", None), (None, "wrong")):
        principal = authenticator.authenticate(*args)
        assert principal == ANONYMOUS
        assert principal.scopes == ALL_SCOPES
        assert principal.method is AuthMethod.NONE
    assert authenticator.describe()["enabled"] is False
    assert "disabled" in authenticator.describe()["warning"]


def test_describe_in_jwt_mode(auth: Authenticator) -> None:
    info = auth.describe()
    assert info["enabled"] is True
    assert info["methods"] == ["jwt", "api-key"]
    assert DEV_KEY not in json.dumps(info)


# ------------------------------------------------------------------------------------------- configuration


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"mode": AuthMode.JWT}, "mode jwt"),
        ({"mode": AuthMode.JWT, "jwks_file": Path("jwks.json")}, "audience"),
        ({"mode": AuthMode.JWT, "jwks_url": "https://idp.example.test/jwks"}, "audience"),
        ({"mode": AuthMode.JWT, "jwks_file": Path("jwks.json"), "jwks_url": "https://idp/jwks", "audience": AUDIENCE}, "jwks_file, jwks_url"),
        ({"mode": AuthMode.JWT, "jwks_url": "file:///etc/passwd", "audience": AUDIENCE}, "jwks_url"),
        ({"mode": AuthMode.JWT, "jwks_url": "idp.example.test/jwks", "audience": AUDIENCE}, "jwks_url"),
        ({"mode": AuthMode.JWT, "jwks_file": Path("j"), "audience": ""}, "audience"),
        ({"mode": AuthMode.JWT, "jwks_file": Path("j"), "audience": AUDIENCE, "issuer": " "}, "issuer"),
        ({"mode": AuthMode.JWT, "jwks_file": Path("j"), "audience": AUDIENCE, "leeway_s": -1}, "leeway_s"),
        ({"mode": AuthMode.JWT, "jwks_file": Path("j"), "audience": AUDIENCE, "leeway_s": float("nan")}, "leeway_s"),
        ({"mode": AuthMode.JWT, "jwks_file": Path("j"), "audience": AUDIENCE, "leeway_s": 3600}, "leeway_s"),
        ({"mode": AuthMode.JWT, "jwks_url": "http://idp/jwks", "audience": AUDIENCE, "jwks_timeout_s": 0}, "jwks_timeout_s"),
        ({"mode": AuthMode.JWT, "jwks_url": "http://idp/jwks", "audience": AUDIENCE, "jwks_lifespan_s": -5}, "jwks_lifespan_s"),
        ({"mode": AuthMode.JWT, "api_keys": {DEV_KEY: frozenset({"trajcast.fly"})}}, "api_keys"),
        ({"mode": AuthMode.JWT, "api_keys": {DEV_KEY: frozenset()}}, "api_keys"),
        ({"mode": AuthMode.JWT, "api_keys": {"short": frozenset({Scope.READ})}}, "api_keys"),
        ({"mode": AuthMode.JWT, "api_keys": {f" {DEV_KEY}": frozenset({Scope.READ})}}, "api_keys"),
        ({"mode": "maybe"}, "mode"),
    ],
)
def test_config_validation(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError) as info:
        AuthConfig(**kwargs)
    assert str(info.value).startswith(field)
    assert "short" not in str(info.value)  # keys are not echoed
    assert DEV_KEY not in str(info.value)


def test_config_normalises_and_hides_keys(jwks_file: Path) -> None:
    config = AuthConfig(mode="jwt", jwks_file=str(jwks_file), audience=AUDIENCE, api_keys={DEV_KEY: ["trajcast.admin"]})  # type: ignore[arg-type]
    assert config.mode is AuthMode.JWT
    assert config.jwks_file == jwks_file
    assert config.api_keys == {DEV_KEY: frozenset({Scope.ADMIN})}
    assert config.algorithms == ("RS256",)
    assert DEV_KEY not in repr(config)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "cannot read"),
        ("{not json", "not JSON"),
        ('{"kty": "RSA"}', "JWK Set"),
        ('{"keys": []}', "keys"),
        ('{"keys": [{"kty": "oct", "k": "c2VjcmV0", "kid": "h"}]}', "no RSA signing key"),
    ],
)
def test_bad_jwks_file(tmp_path: Path, content: str | None, message: str) -> None:
    path = tmp_path / "jwks.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ConfigError, match=message) as info:
        Authenticator(AuthConfig(mode=AuthMode.JWT, jwks_file=path, audience=AUDIENCE))
    assert str(info.value).startswith("jwks_file")


def test_encryption_keys_in_the_jwks_are_not_used(tmp_path: Path, key_a: KeyPair) -> None:
    path = tmp_path / "jwks.json"
    path.write_text(json.dumps({"keys": [key_a.jwk | {"use": "enc"}]}))
    with pytest.raises(ConfigError, match="no RSA signing key"):
        Authenticator(AuthConfig(mode=AuthMode.JWT, jwks_file=path, audience=AUDIENCE))


# ------------------------------------------------------------------------------------------- JWKS by URL


class JwksServer:
    """A JWKS on a real local HTTP server (thread); ``document`` may be changed, ``hits`` counts GETs."""

    def __init__(self, document: dict[str, Any]) -> None:
        self.document: dict[str, Any] | str = document
        self.status = 200
        self.hits = 0
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                outer.hits += 1
                body = (outer.document if isinstance(outer.document, str) else json.dumps(outer.document)).encode()
                self.send_response(outer.status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args: Any) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/.well-known/jwks.json"
        # poll_interval: how long shutdown() may wait for the loop to notice (the default 0.5 s, every test)
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(5)


@pytest.fixture(autouse=True)
def _no_proxy(monkeypatch: pytest.MonkeyPatch) -> None:
    """urllib (PyJWKClient) and httpx must reach 127.0.0.1 directly."""
    for name in ("http_proxy", "https_proxy", "all_proxy", "HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY"):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def jwks_server(key_a: KeyPair) -> Iterator[JwksServer]:
    server = JwksServer(jwks(key_a))
    yield server
    server.close()


def url_auth(url: str, **kwargs: Any) -> Authenticator:
    return Authenticator(AuthConfig(mode=AuthMode.JWT, jwks_url=url, audience=AUDIENCE, jwks_timeout_s=kwargs.pop("jwks_timeout_s", 2.0), **kwargs))


def test_jwks_url_is_fetched_once_and_cached(jwks_server: JwksServer, key_a: KeyPair, key_a_impostor: KeyPair) -> None:
    authenticator = url_auth(jwks_server.url)
    assert jwks_server.hits == 0  # lazily, so the service starts while the IdP is down
    assert authenticator.authenticate(token(key_a, scope="trajcast.write")).scopes == {Scope.WRITE, Scope.READ}
    assert authenticator.authenticate(token(key_a)).subject == "pilot-7"
    assert jwks_server.hits == 1
    assert reason_of(authenticator, token(key_a_impostor)) is AuthFailure.BAD_SIGNATURE
    assert reason_of(authenticator, token(key_a, aud="other")) is AuthFailure.WRONG_AUDIENCE


def test_jwks_url_unknown_kid_and_rotation(jwks_server: JwksServer, key_a: KeyPair, key_other: KeyPair) -> None:
    authenticator = url_auth(jwks_server.url, jwks_refresh_cooldown_s=0.0)
    assert authenticator.authenticate(token(key_a)).subject == "pilot-7"
    assert reason_of(authenticator, token(key_other)) is AuthFailure.UNKNOWN_KEY
    assert reason_of(authenticator, token(key_a, kid=None)) is AuthFailure.UNKNOWN_KEY
    jwks_server.document = jwks(key_a, key_other)  # the IdP rotates in a new key
    assert authenticator.authenticate(token(key_other)).subject == "pilot-7"


def test_jwks_url_refresh_for_unknown_kids_is_rate_limited(jwks_server: JwksServer, key_a: KeyPair, key_other: KeyPair) -> None:
    authenticator = url_auth(jwks_server.url, jwks_refresh_cooldown_s=60.0)
    authenticator.authenticate(token(key_a))
    for _ in range(5):
        assert reason_of(authenticator, token(key_other)) is AuthFailure.UNKNOWN_KEY
    assert jwks_server.hits == 1


@pytest.mark.parametrize(
    ("status", "document"),
    [(500, {"error": "boom"}), (200, "<html>not json</html>"), (200, '["not", "an", "object"]'), (200, {"keys": []})],
)
def test_jwks_url_bad_answers(jwks_server: JwksServer, key_a: KeyPair, status: int, document: Any) -> None:
    jwks_server.status = status
    jwks_server.document = document
    with pytest.raises(AuthError, match="cannot fetch JWKS") as info:
        url_auth(jwks_server.url).authenticate(token(key_a))
    assert info.value.reason is AuthFailure.JWKS_UNAVAILABLE


def test_jwks_url_unreachable(key_a: KeyPair) -> None:
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with pytest.raises(AuthError, match="cannot fetch JWKS") as info:
        url_auth(f"http://127.0.0.1:{port}/jwks.json").authenticate(token(key_a))
    assert info.value.reason is AuthFailure.JWKS_UNAVAILABLE


def test_jwks_url_timeout(key_a: KeyPair) -> None:
    with socket.socket() as sock:  # accepts connections (backlog) but never answers
        sock.bind(("127.0.0.1", 0))
        sock.listen(4)
        authenticator = url_auth(f"http://127.0.0.1:{sock.getsockname()[1]}/jwks.json", jwks_timeout_s=0.3)
        start = time.monotonic()
        assert reason_of(authenticator, token(key_a)) is AuthFailure.JWKS_UNAVAILABLE
        assert time.monotonic() - start < 5.0


# ------------------------------------------------------------------------------------------- FastAPI over HTTP


def make_app(authenticator: Authenticator, others: dict[str, Authenticator]) -> FastAPI:
    app = FastAPI()
    add_error_handlers(app)  # the service's: AuthError 401, ForbiddenError 403, JwksUnavailableError 503
    app.state.authenticator = authenticator
    ReadPrincipal = Annotated[Principal, Depends(require(Scope.READ))]
    WritePrincipal = Annotated[Principal, Depends(require(Scope.WRITE))]

    def as_json(principal: Principal) -> dict[str, Any]:
        return {"subject": principal.subject, "scopes": sorted(principal.scopes), "method": principal.method}

    @app.get("/healthz")
    def healthz() -> dict[str, Any]:
        return {"status": "ok", "auth": app.state.authenticator.describe()}

    @app.get("/tracks")
    def tracks(principal: ReadPrincipal) -> dict[str, Any]:
        return as_json(principal)

    @app.post("/plans")
    def plans(principal: WritePrincipal) -> dict[str, Any]:
        return as_json(principal)

    for name, other in others.items():
        getter: AuthenticatorGetter = lambda _conn, other=other: other  # noqa: E731

        @app.post(f"/{name}/plans")
        def other_plans(principal: Annotated[Principal, Depends(require(Scope.WRITE, getter))]) -> dict[str, Any]:
            return as_json(principal)

    return app


@contextlib.contextmanager
def serve(app: FastAPI) -> Iterator[str]:
    """Run ``app`` with uvicorn on 127.0.0.1 (ephemeral port) in a thread; yields the base URL."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 10.0
        while not server.started:
            assert thread.is_alive(), "uvicorn stopped during start-up"
            assert time.monotonic() < deadline, "uvicorn did not start within 10 s"
            time.sleep(0.02)
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10.0)
        sock.close()


@pytest.fixture(scope="module")
def client(auth: Authenticator) -> Iterator[httpx.Client]:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        dead_port = sock.getsockname()[1]
    others = {
        "off": Authenticator(AuthConfig(mode=AuthMode.OFF)),
        "idp-down": url_auth(f"http://127.0.0.1:{dead_port}/jwks.json", jwks_timeout_s=1.0),
    }
    with serve(make_app(auth, others)) as base_url, httpx.Client(base_url=base_url, timeout=10.0, trust_env=False) as http:
        yield http


def bearer(tok: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {tok}"}


def test_http_401_without_credentials(client: httpx.Client) -> None:
    for method, path in (("GET", "/tracks"), ("POST", "/plans")):
        response = client.request(method, path)
        assert response.status_code == 401
        assert response.headers["WWW-Authenticate"] == 'Bearer realm="trajcast"'
        assert "missing credentials" in response.json()["detail"]


@pytest.mark.parametrize(
    "headers",
    [bearer("garbage"), {"Authorization": "Basic dXNlcjpwYXNz"}, {"Authorization": "Bearer"}, {"X-API-Key": "wrong-key-0123456789"}],
)
def test_http_401_with_bad_credentials(client: httpx.Client, headers: dict[str, str]) -> None:
    response = client.post("/plans", headers=headers)
    assert response.status_code == 401
    assert response.headers["WWW-Authenticate"] == 'Bearer realm="trajcast", error="invalid_token"'


def test_http_401_expired(client: httpx.Client, key_a: KeyPair) -> None:
    response = client.get("/tracks", headers=bearer(token(key_a, exp=int(time.time()) - 600)))
    assert response.status_code == 401
    assert "expired" in response.json()["detail"]
    assert 'error="invalid_token"' in response.headers["WWW-Authenticate"]


def test_http_403_without_the_scope(client: httpx.Client, key_a: KeyPair) -> None:
    for credentials in (bearer(token(key_a, scope="trajcast.read")), {"X-API-Key": READ_KEY}):
        response = client.post("/plans", headers=credentials)
        assert response.status_code == 403
        assert response.json()["detail"] == "missing scope trajcast.write"
        assert response.headers["WWW-Authenticate"] == 'Bearer realm="trajcast", error="insufficient_scope", scope="trajcast.write"'


def test_http_200_with_the_scope(client: httpx.Client, key_a: KeyPair) -> None:
    response = client.get("/tracks", headers=bearer(token(key_a, scope="trajcast.read")))
    assert response.status_code == 200
    assert response.json() == {"subject": "pilot-7", "scopes": ["trajcast.read"], "method": "jwt"}
    response = client.post("/plans", headers=bearer(token(key_a, scope="trajcast.write")))
    assert response.status_code == 200
    assert response.json()["scopes"] == ["trajcast.read", "trajcast.write"]
    response = client.post("/plans", headers=bearer(token(key_a, scope="trajcast.admin")))
    assert response.status_code == 200


def test_http_api_key_header(client: httpx.Client) -> None:
    response = client.post("/plans", headers={"X-API-Key": DEV_KEY})
    assert response.status_code == 200
    assert response.json()["method"] == "api-key"


def test_http_access_token_query(client: httpx.Client, key_a: KeyPair) -> None:
    tok = token(key_a, scope="trajcast.write")
    assert client.post("/plans", params={"access_token": tok}).status_code == 200
    # the same token in two places is refused (RFC 6750: one method per request)
    response = client.post("/plans", params={"access_token": tok}, headers=bearer(tok))
    assert response.status_code == 401
    assert 'error="invalid_request"' in response.headers["WWW-Authenticate"]


def test_http_auth_off_and_custom_getter(client: httpx.Client) -> None:
    response = client.post("/off/plans")
    assert response.status_code == 200
    assert response.json() == {"subject": "anonymous", "scopes": sorted(ALL_SCOPES), "method": "none"}
    assert client.post("/plans").status_code == 401  # the app's own authenticator is unchanged


def test_http_503_when_the_jwks_cannot_be_fetched(client: httpx.Client, key_a: KeyPair) -> None:
    response = client.post("/idp-down/plans", headers=bearer(token(key_a, scope="trajcast.write")))
    assert response.status_code == 503
    assert response.json()["detail"].startswith("cannot fetch JWKS")
    assert "Retry-After" in response.headers
    assert "127.0.0.1" not in response.text  # the IdP's address stays in the log


def test_http_healthz_and_openapi(client: httpx.Client) -> None:
    assert client.get("/healthz").json()["auth"]["enabled"] is True
    assert client.post("/off/plans").status_code == 200
    schemes = client.get("/openapi.json").json()["components"]["securitySchemes"]
    assert schemes["HTTPBearer"] == {"type": "http", "scheme": "bearer", "description": schemes["HTTPBearer"]["description"]}
    assert schemes["APIKeyHeader"]["name"] == "X-API-Key"
    assert schemes["APIKeyQuery"] == {"type": "apiKey", "in": "query", "name": "access_token", "description": schemes["APIKeyQuery"]["description"]}


# ------------------------------------------------------------------------------------------- WebSocket


def ws_app(authenticator: Authenticator) -> FastAPI:
    """A stream that authenticates from the query / headers, or from its first message ({"token": ...})."""
    app = FastAPI()
    app.state.authenticator = authenticator

    @app.websocket("/stream")
    async def stream(websocket: WebSocket, first: bool = False) -> None:
        await websocket.accept()
        token_in_message = (await websocket.receive_json()).get("token") if first else None
        try:
            principal = authenticate_websocket(websocket, token_in_message, scope=Scope.WRITE)
        except (AuthError, ForbiddenError) as err:
            await websocket.close(code=1008, reason=str(err)[:120])
            return
        await websocket.send_json({"subject": principal.subject, "method": principal.method})
        await websocket.close()

    return app


def test_websocket_authentication(auth: Authenticator, key_a: KeyPair) -> None:
    write, read = token(key_a, scope="trajcast.write"), token(key_a, scope="trajcast.read")
    with TestClient(ws_app(auth)) as test_client:
        with test_client.websocket_connect(f"/stream?access_token={write}") as ws:
            assert ws.receive_json() == {"subject": "pilot-7", "method": "jwt"}
        with test_client.websocket_connect("/stream?first=true") as ws:
            ws.send_json({"token": write})
            assert ws.receive_json()["subject"] == "pilot-7"
        with test_client.websocket_connect("/stream", headers={"X-API-Key": DEV_KEY}) as ws:
            assert ws.receive_json()["method"] == "api-key"
        cases = [
            ("/stream", None, "missing credentials"),
            (f"/stream?access_token={read}", None, "missing scope trajcast.write"),
            ("/stream?first=true", "garbage", "malformed"),
            (f"/stream?first=true&access_token={write}", write, "one place"),
        ]
        for path, first_message, expected in cases:
            with test_client.websocket_connect(path) as ws:
                if first_message is not None:
                    ws.send_json({"token": first_message})
                with pytest.raises(WebSocketDisconnect) as info:
                    ws.receive_json()
            assert info.value.code == 1008
            assert expected in info.value.reason


def test_websocket_auth_off() -> None:
    with TestClient(ws_app(Authenticator(AuthConfig(mode=AuthMode.OFF)))) as test_client, test_client.websocket_connect("/stream") as ws:
        assert ws.receive_json() == {"subject": "anonymous", "method": "none"}
