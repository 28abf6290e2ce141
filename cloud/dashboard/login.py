"""Who may read the dashboard: the bearer token, or a login session (a cookie) obtained with it.

    gate = Login(http_section)               # [http] token, login, session_s, tls
    app.add_middleware(LoginGate, login=gate)

With ``[http] login`` on (``true``, or ``auto`` off loopback) every ``/api/...`` route but the
login itself, the session check and the OpenAPI document needs ``Authorization: Bearer <token>``
or the session cookie of ``POST /api/login {"token": ...}``: the event stream and capture files
too. Pages and static files stay public (they hold no data). A session is a random id held here
only (in memory: a restart logs everyone out) with an expiry; the cookie is HttpOnly,
SameSite=Strict and, over TLS, Secure. Wrong tokens are compared in constant time, logged once
per client and, past :data:`MAX_FAILURES` in :data:`WINDOW_S`, answered 429 for the rest of the
window.
"""

from __future__ import annotations

import hmac
import logging
import re
import secrets
import threading
import time

from fastapi.responses import JSONResponse
from starlette.requests import Request

log = logging.getLogger("machdr.cloud.dashboard")
COOKIE = "machdr_session"
SID = re.compile(r"^[A-Za-z0-9_-]{43}$")            # secrets.token_urlsafe(32)
PUBLIC = frozenset({"/api/login", "/api/logout", "/api/session", "/api/openapi.json"})
MAX_FAILURES = 10          # wrong tokens per client ...
WINDOW_S = 60.0            # ... per this window, then 429 until it ends
MAX_SESSIONS = 1000        # past it the oldest session ends
MAX_CLIENTS = 10000        # failure counters kept (the oldest dropped past it)


class Login:
    """Sessions and wrong-token bookkeeping of one dashboard (thread-safe)."""

    def __init__(self, http):
        self.http = http
        self._sessions: dict[str, float] = {}        # session id -> expiry (monotonic s)
        self._fails: dict[str, tuple[int, float]] = {}   # client -> (count, window start)
        self._lock = threading.Lock()

    @property
    def required(self) -> bool:
        return bool(self.http.login_required)

    # --- the token ----------------------------------------------------------------------------
    def token_ok(self, given: str) -> bool:
        token = self.http.token
        return token is not None and hmac.compare_digest(given.encode(), token.encode())

    def blocked(self, client: str) -> float:
        """Seconds until ``client`` may try a token again (0: now)."""
        with self._lock:
            n, t0 = self._fails.get(client, (0, 0.0))
            left = t0 + WINDOW_S - time.monotonic()
            return left if n >= MAX_FAILURES and left > 0 else 0.0

    def failed(self, client: str, what: str) -> None:
        """Count a wrong token of ``client``; logged once per client and window."""
        now = time.monotonic()
        with self._lock:
            n, t0 = self._fails.get(client, (0, now))
            if now - t0 > WINDOW_S:
                n, t0 = 0, now
            self._fails[client] = (n + 1, t0)
            if len(self._fails) > MAX_CLIENTS:
                self._fails.pop(next(iter(self._fails)))
        if n == 0:
            log.warning("dashboard: wrong token (%s) from %s; further ones from it for %.0f s are "
                        "not logged, past %d answered 429", what, client, WINDOW_S, MAX_FAILURES)

    # --- sessions -----------------------------------------------------------------------------
    def new_session(self) -> str:
        sid = secrets.token_urlsafe(32)
        now = time.monotonic()
        with self._lock:
            for k in [k for k, t in self._sessions.items() if t <= now]:
                del self._sessions[k]
            while len(self._sessions) >= MAX_SESSIONS:
                self._sessions.pop(next(iter(self._sessions)))
            self._sessions[sid] = now + self.http.session_s
        return sid

    def session_ok(self, sid: str | None) -> bool:
        if not sid or not SID.match(sid):
            return False
        with self._lock:
            t = self._sessions.get(sid)
            if t is None:
                return False
            if t <= time.monotonic():
                del self._sessions[sid]
                return False
            return True

    def end_session(self, sid: str | None) -> None:
        with self._lock:
            self._sessions.pop(sid or "", None)

    @property
    def sessions(self) -> int:
        return len(self._sessions)

    # --- one request --------------------------------------------------------------------------
    def who(self, request: Request) -> str | None:
        """``"bearer"`` or ``"session"`` when the request carries a valid credential, else None
        (a wrong bearer token is counted as a failure)."""
        auth = request.headers.get("authorization", "")
        scheme, _, cred = auth.partition(" ")
        if scheme.lower() == "bearer" and cred:
            if self.blocked(client_of(request)):
                return None    # not even compared: the client guessed too often
            if self.token_ok(cred.strip()):
                return "bearer"
            self.failed(client_of(request), "bearer")
            return None
        return "session" if self.session_ok(request.cookies.get(COOKIE)) else None

    def cookie(self, resp, sid: str) -> None:
        resp.set_cookie(COOKIE, sid, max_age=int(self.http.session_s), path="/", httponly=True,
                        secure=bool(self.http.tls), samesite="strict")

    def forget_cookie(self, resp) -> None:
        resp.delete_cookie(COOKIE, path="/", httponly=True, secure=bool(self.http.tls),
                           samesite="strict")


def client_of(request: Request) -> str:
    return request.client.host if request.client else "?"


def same_origin(request: Request) -> bool:
    """A cookie-authenticated action must come from this dashboard's own pages: an ``Origin``
    header, when the browser sends one, names this host (SameSite=Strict is the first guard)."""
    origin = request.headers.get("origin")
    if origin is None:
        return True
    host = request.headers.get("host", "")
    return origin.split("://", 1)[-1] == host


def unauthorised() -> JSONResponse:
    return JSONResponse({"detail": "log in first: POST /api/login {\"token\": \"<[http] token>\"} "
                                   "(the page shows a form), or send Authorization: Bearer <token>"},
                        status_code=401, headers={"WWW-Authenticate": "Bearer"})


class LoginGate:
    """ASGI middleware: with login required, 401 for an ``/api/`` route without a credential."""

    def __init__(self, app, login: Login):
        self.app, self.login = app, login

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or not self.login.required:
            return await self.app(scope, receive, send)
        path = scope.get("path", "")
        if (path.startswith("/api/") and path not in PUBLIC and scope.get("method") != "OPTIONS"):
            request = Request(scope)
            if self.login.who(request) is None:
                wait = self.login.blocked(client_of(request))
                resp = (JSONResponse({"detail": f"too many wrong tokens: try again in {wait:.0f} s"},
                                     status_code=429, headers={"Retry-After": str(int(wait) + 1)})
                        if wait else unauthorised())
                return await resp(scope, receive, send)
        return await self.app(scope, receive, send)
