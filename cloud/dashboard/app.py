"""The dashboard's web application: pages, the JSON API they use, live events.

    app = create_app(Context(store, data_dir, http_section, machine_of, ...))

On loopback (as shipped) read-only without credentials; with ``[http] login`` on (``true``, or
``auto`` off loopback) every read under ``/api/`` needs the token as a bearer or the session
cookie of ``POST /api/login`` (:mod:`.login`). Approving a pending recommendation and requesting
a capture need ``Authorization: Bearer <[http] token>`` (or that session) and are forwarded to the
machine's agent, which runs its own checks (see :mod:`.actions`). Every request body is limited
to ``[http] max_request_bytes`` (413 past it). The OpenAPI document is at ``/api/openapi.json``
and rendered, offline, at ``/api``.
"""


import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Callable, Literal, Optional

from fastapi import Depends, FastAPI, HTTPException, Path as PathParam, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field

from . import approval, trends as trend_series, views
from .actions import AgentUnreachable, RequestLog, ask_agent
from .figures import Figures
from .live import Hub
from .login import COOKIE, Login, LoginGate, client_of, same_origin

log = logging.getLogger("machdr.cloud.dashboard")
STATIC = Path(__file__).with_name("static")
ID = r"^[A-Za-z0-9_-]{1,64}$"
WHO = r"^[A-Za-z0-9_.@ -]{1,64}$"
CSP = ("default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
       "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'")

FOXGLOVE = "https://app.foxglove.dev"   # the origin allowed to read capture files ("open in Foxglove")
MachineId = Annotated[str, PathParam(pattern=ID, description="Machine id, e.g. mcu5x.")]


@dataclass
class Context:
    """What the application serves from; built by the daemon component or the CLI."""

    store: object                                   # machdr.cloud.store.Store
    data_dir: Path
    http: object                                    # machdr.cloud.config.HttpSection
    machine_of: Callable[[str], object | None]      # machine id -> Machine (or None)
    requests: RequestLog
    session: Callable[[], object | None] = lambda: None   # the Zenoh session, once open
    fleet: object | None = None                     # live.LiveFleet, once subscribed
    hub: Hub = field(default_factory=Hub)

    def snapshot(self) -> dict | None:
        return self.fleet.snapshot() if self.fleet is not None else None


# --- request bodies ------------------------------------------------------------------------------

class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ApproveRequest(_Body):
    rec_id: str = Field(pattern=ID, description="A pending recommendation's id.")
    who: Optional[str] = Field(None, pattern=WHO, description="Who approves (recorded as "
                               "``dashboard:<who>`` in the agent's audit log).")


class LoginRequest(_Body):
    token: str = Field(min_length=1, max_length=1024, description="The [http] token.")


class CaptureRequest(_Body):
    axis: str = Field(pattern=r"^[A-Za-z]{1,4}$", description="Axis to excite, e.g. X.")
    loop: Literal["both", "velocity", "position"] = "both"
    duration_s: Optional[float] = Field(None, gt=0, le=120, description="Sweep length per loop.")
    who: Optional[str] = Field(None, pattern=WHO)


# --- limits and headers --------------------------------------------------------------------------

class LimitBody:
    """ASGI middleware: 413 for a body over ``max_bytes`` (declared or streamed)."""

    def __init__(self, app, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        cl = headers.get(b"content-length")
        if cl is not None and (not cl.isdigit() or int(cl) > self.max_bytes):
            resp = JSONResponse({"detail": f"request body over {self.max_bytes} bytes "
                                 "([http] max_request_bytes)"}, status_code=413)
            return await resp(scope, receive, send)
        seen = 0

        async def limited():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    raise HTTPException(413, f"request body over {self.max_bytes} bytes "
                                             "([http] max_request_bytes)")
            return msg

        return await self.app(scope, limited, send)


def _headers(resp: Response, path: str) -> None:
    resp.headers.setdefault("Content-Security-Policy", CSP)
    resp.headers.setdefault("X-Content-Type-Options", "nosniff")
    resp.headers.setdefault("Referrer-Policy", "no-referrer")
    if path.startswith("/api/") and "/figures/" not in path and "/plots/" not in path:
        resp.headers.setdefault("Cache-Control", "no-store")


def only(*names: str):
    """A dependency refusing query parameters other than ``names`` (a typo is an error)."""
    def check(request: Request) -> None:
        bad = sorted(set(request.query_params) - set(names))
        if bad:
            raise HTTPException(422, f"unknown query parameter(s) {', '.join(bad)}; allowed: "
                                     f"{', '.join(names) or 'none'}")
    return Depends(check)


# --- the application -------------------------------------------------------------------------------

def create_app(ctx: Context) -> FastAPI:
    app = FastAPI(title="Machine Dr. dashboard", version="1",
                  description="Fleet, tuning, monitoring and history of the machines the cloud "
                              "knows. On loopback read-only without credentials; off loopback (or "
                              "[http] login = true) reads need the token too, as a bearer or the "
                              "session cookie of POST /api/login; actions need "
                              "`Authorization: Bearer <token>` ([http] token in cloud.toml) or "
                              "that session.",
                  docs_url=None, redoc_url=None, openapi_url="/api/openapi.json")
    app.add_middleware(LimitBody, max_bytes=ctx.http.max_request_bytes)
    gate = Login(ctx.http)
    app.add_middleware(LoginGate, login=gate)
    app.state.ctx, app.state.login = ctx, gate
    figures = Figures(ctx.store, ctx.data_dir, ctx.machine_of)
    bearer = HTTPBearer(auto_error=False, description="[http] token of cloud.toml")

    @app.middleware("http")
    async def security_headers(request: Request, call_next):
        resp = await call_next(request)
        _headers(resp, request.url.path)
        return resp

    def machine(mid: str) -> str:
        if not views.known(ctx.store, ctx.snapshot(), mid):
            raise HTTPException(404, f"unknown machine {mid!r}; GET /api/machines lists them")
        return mid

    def authorised(request: Request,
                   cred: Annotated[Optional[HTTPAuthorizationCredentials], Depends(bearer)]) -> str:
        client = client_of(request)
        if ctx.http.token is None:
            raise HTTPException(403, "actions are disabled: no [http] token in cloud.toml")
        if cred is None:
            if gate.session_ok(request.cookies.get(COOKIE)):   # logged in with the token
                if not same_origin(request):
                    raise HTTPException(403, "an action with the session cookie must come from "
                                             "this dashboard's pages (Origin differs)")
                return client
            raise HTTPException(401, "this action needs Authorization: Bearer <token> (or log in)",
                                headers={"WWW-Authenticate": "Bearer"})
        if gate.blocked(client):
            raise HTTPException(429, "too many wrong tokens: try again in a minute")
        if not gate.token_ok(cred.credentials):
            gate.failed(client, "action")
            raise HTTPException(403, "wrong token")
        return client

    # --- login (docs/security.md, "The dashboard's HTTP") ---------------------------------------
    @app.post("/api/login", tags=["login"], summary="Log in with the token: sets the session cookie",
              responses={403: {"description": "wrong token, or no [http] token"},
                         429: {"description": "too many wrong tokens"}})
    def login(request: Request, body: LoginRequest):
        """Sets ``machdr_session`` (HttpOnly, SameSite=Strict, Secure over TLS), valid for
        ``[http] session_s``; it then counts for reads and actions like the bearer token."""
        client = client_of(request)
        if ctx.http.token is None:
            raise HTTPException(403, "no [http] token in cloud.toml: there is nothing to log in with")
        wait = gate.blocked(client)
        if wait:
            raise HTTPException(429, f"too many wrong tokens: try again in {wait:.0f} s",
                                headers={"Retry-After": str(int(wait) + 1)})
        if not gate.token_ok(body.token):
            gate.failed(client, "login")
            raise HTTPException(403, "wrong token")
        resp = JSONResponse({"ok": True, "session_s": ctx.http.session_s})
        gate.cookie(resp, gate.new_session())
        log.info("dashboard: login from %s", client)
        return resp

    @app.post("/api/logout", tags=["login"], summary="End this browser's session")
    def logout(request: Request):
        gate.end_session(request.cookies.get(COOKIE))
        resp = JSONResponse({"ok": True})
        gate.forget_cookie(resp)
        return resp

    @app.get("/api/session", tags=["login"], summary="Whether reads need a login, and whether "
             "this browser has a session", dependencies=[only()])
    def session(request: Request):
        return {"login": gate.required, "session": gate.session_ok(request.cookies.get(COOKIE)),
                "tls": bool(ctx.http.tls)}

    # --- pages --------------------------------------------------------------------------------
    page = lambda name: FileResponse(STATIC / name, media_type="text/html")  # noqa: E731

    @app.get("/", include_in_schema=False)
    def index():
        return page("index.html")

    @app.get("/machines/{mid}", include_in_schema=False)
    def machine_page(request: Request, mid: str):
        if not re.match(ID, mid):
            return HTMLResponse("<!DOCTYPE html><title>unknown machine</title><p>Unknown machine. "
                                '<a href="/">Fleet</a></p>', status_code=404)
        if gate.required and gate.who(request) is None:
            return page("machine.html")     # whether it exists is data: the page asks to log in
        if not views.known(ctx.store, ctx.snapshot(), mid):
            return HTMLResponse("<!DOCTYPE html><title>unknown machine</title><p>Unknown machine. "
                                '<a href="/">Fleet</a></p>', status_code=404)
        return page("machine.html")

    @app.get("/api", include_in_schema=False)
    def api_page():
        return page("api.html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    # --- read-only API ------------------------------------------------------------------------
    @app.get("/api/health", tags=["read"], summary="Is the dashboard up, live, able to act")
    def health():
        return {"ok": True, "zenoh": ctx.session() is not None, "live": ctx.fleet is not None,
                "actions": ctx.http.token is not None, "sse_clients": ctx.hub.clients}

    @app.get("/api/machines", tags=["read"], summary="Every machine seen (the fleet page)",
             dependencies=[only()])
    def machines():
        """Alive (liveliness when live, else the history's last word), last capture, last
        recommendation and whether it was applied, drift flags, live monitoring summaries."""
        return views.fleet(ctx.store, ctx.snapshot(), ctx.machine_of)

    @app.get("/api/machines/{mid}", tags=["read"], summary="One machine", dependencies=[only()])
    def machine_one(mid: MachineId):
        machine(mid)
        return next(r for r in views.fleet(ctx.store, ctx.snapshot(), ctx.machine_of) if r["machine_id"] == mid)

    def status_of(mid: str) -> dict:
        """The agent's gains and pending ids: live when Zenoh is, else its last word stored."""
        snap = (ctx.snapshot() or {}).get("machines", {}).get(mid) or {}
        if snap.get("gains"):
            return {"gains": snap["gains"], "pending": snap.get("pending") or [], "live": True}
        row = next((r for r in ctx.store.machines() if r["machine_id"] == mid), {})
        return {**(row.get("info") or {}), "live": False}

    @app.get("/api/machines/{mid}/tuning", tags=["read"], dependencies=[only()],
             summary="Tuning view: models, gains, predictions, constraints, figures")
    def tuning(mid: MachineId):
        """Per axis the identified parameters with 1σ, the current (agent) and recommended
        Kpp/Kvp/Kvi, predicted bandwidths and margins before/after, binding and infeasible
        constraints, and the URLs of its figures; per plane the circular test."""
        machine(mid)
        st = status_of(mid)
        return views.tuning(ctx.store, ctx.machine_of(mid), mid, st, live=st["live"])

    @app.get("/api/machines/{mid}/trends", tags=["read"], dependencies=[only()],
             summary="Per axis over time: identified parameters ±1σ, settings, predicted margins, "
                     "verification error, applied")
    def trends(mid: MachineId):
        """``axes``: one list per axis of points ``{at, utc, kind, model_id | rec_id, values,
        stderr}``; kinds ``model``, ``recommendation``, ``applied``, ``verification``."""
        machine(mid)
        return trend_series.trends(ctx.store, mid)

    @app.get("/api/machines/{mid}/plots/{what}", tags=["read"],
             summary="An axis's plots (or the circle tests) as data for the interactive plots")
    def plot_data(mid: MachineId, what: Annotated[str, PathParam(
            pattern=r"^([A-Za-z]{1,4}|circle)$", description="An axis letter, or circle")],
                  v: Annotated[Optional[str], Query(max_length=80, description="cache key")] = None):
        """Per loop the measured FRF with coherence and the model at the capture's gains; the
        open loops before/after with GM/PM and their crossovers; the closed position loop
        before/after (model, measured, −3 dB bandwidths). ``circle``: per plane the radial error
        [µm] over the angle [deg], before and after."""
        machine(mid)
        out = figures.data(mid, what if what == "circle" else what.upper())
        if out is None:
            raise HTTPException(404, f"no plots of {what} for {mid} (not identified or tuned yet?)")
        return JSONResponse(views.clean(out), headers={"Cache-Control": "private, max-age=3600"})

    @app.get("/api/machines/{mid}/figures/{name}", tags=["read"],
             summary="A figure of the report as PNG",
             responses={200: {"content": {"image/png": {}}}, 404: {}})
    def figure(mid: MachineId, name: Annotated[str, PathParam(
            pattern=r"^[A-Za-z0-9_]{1,40}\.png$",
            description="bode_<axis>.png, position_loop_<axis>.png or circle_<plane>.png")],
               v: Annotated[Optional[str], Query(max_length=80, description="cache key")] = None):
        machine(mid)
        data = figures.get(mid, name)
        if data is None:
            raise HTTPException(404, f"no figure {name} for {mid} (not identified or tuned yet?)")
        return Response(data, media_type="image/png",
                        headers={"Cache-Control": "private, max-age=3600"})

    @app.get("/api/machines/{mid}/history", tags=["read"], dependencies=[only("axis", "kind", "limit")],
             summary="Captures, models, recommendations, changes and requests in time order")
    def history(mid: MachineId,
                axis: Annotated[Optional[str], Query(pattern=r"^[A-Za-z]{1,4}$")] = None,
                kind: Annotated[Optional[list[Literal[views.KINDS]]], Query()] = None,
                limit: Annotated[Optional[int], Query(ge=1, le=100_000)] = None):
        """Refusals carry the agent's reason in ``detail.reason``; each capture has a
        ``download`` URL of its MCAP file; ``request`` events are this dashboard's actions."""
        machine(mid)
        return views.history(ctx.store, mid, ctx.requests.entries(mid), axis, kind, limit)

    @app.get("/api/machines/{mid}/captures", tags=["read"], dependencies=[only("axis")],
             summary="Stored captures")
    def captures(mid: MachineId,
                 axis: Annotated[Optional[str], Query(pattern=r"^[A-Za-z]{1,4}$")] = None):
        machine(mid)
        return views.captures(ctx.store, mid, axis)

    @app.get("/api/machines/{mid}/captures/{capture_id}.mcap", tags=["read"],
             summary="Download a capture as its MCAP file",
             responses={200: {"content": {"application/octet-stream": {}}}, 404: {}})
    def capture_file(mid: MachineId, capture_id: Annotated[str, PathParam(pattern=ID)]):
        machine(mid)
        c = ctx.store.has_capture(capture_id)
        if c is None or c["machine_id"] != mid:
            raise HTTPException(404, f"no capture {capture_id!r} of {mid}")
        root = Path(ctx.data_dir).resolve()
        p = (root / c["path"]).resolve()
        if root not in p.parents or not p.is_file():
            raise HTTPException(404, f"the file of capture {capture_id} is missing")
        # Foxglove's web app ("open in Foxglove") reads the file from the user's browser
        return FileResponse(p, media_type="application/octet-stream",
                            filename=f"{capture_id}.mcap", headers={"Access-Control-Allow-Origin": FOXGLOVE})

    @app.options("/api/machines/{mid}/captures/{capture_id}.mcap", include_in_schema=False)
    def capture_file_preflight(mid: MachineId, capture_id: Annotated[str, PathParam(pattern=ID)]):
        """The browser's preflight before Foxglove's page reads a capture (on a loopback or LAN
        dashboard Chrome asks for private-network access too). Read-only: GET, no credentials."""
        return Response(status_code=204, headers={
            "Access-Control-Allow-Origin": FOXGLOVE, "Access-Control-Allow-Methods": "GET",
            "Access-Control-Allow-Private-Network": "true", "Access-Control-Max-Age": "600"})

    @app.get("/api/machines/{mid}/requests", tags=["read"], dependencies=[only()],
             summary="The dashboard's actions on this machine (who, what, outcome)")
    def requests_(mid: MachineId):
        machine(mid)
        return views.clean(ctx.requests.entries(mid))

    @app.get("/api/machines/{mid}/pending", tags=["read"], dependencies=[only()],
             summary="Pending recommendations, as the running agent has them")
    def pending(mid: MachineId):
        machine(mid)
        s = ctx.session()
        if s is None:
            raise HTTPException(503, "no Zenoh connection: start the dashboard with --connect")
        try:
            out = ask_agent(s, mid, "pending", {})
        except AgentUnreachable as exc:
            raise HTTPException(504, str(exc)) from None
        return views.clean(out)

    @app.get("/api/events", tags=["read"], dependencies=[only("machine", "monitor")],
             summary="Server-sent events bridged from Zenoh",
             response_class=StreamingResponse,
             responses={200: {"content": {"text/event-stream": {}}}})
    async def events(machine_: Annotated[Optional[str], Query(alias="machine", pattern=ID)] = None,
                     monitor: bool = False):
        """Events ``hello``, ``alive``, ``status``, ``recommendation``, ``audit`` and, with
        ``monitor=true``, ``monitor`` (following error [m] and current [A] of one block, at most
        100 samples per signal). Optionally of one ``machine`` only."""
        hello = {"live": ctx.fleet is not None, "machine": machine_, "monitor": monitor}
        return StreamingResponse(ctx.hub.stream(machine_, monitor, hello),
                                 media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    # --- actions ------------------------------------------------------------------------------
    def act(mid: str, what: str, action: str, req: dict, client: str) -> JSONResponse:
        who = f"dashboard:{req.pop('who', None) or 'anonymous'}"
        s = ctx.session()
        if s is None:
            rec = ctx.requests.add(mid, action, who, client, req, "unreachable", "no Zenoh connection")
            return JSONResponse(views.clean({"ok": False, "outcome": "unreachable", "request": rec,
                                             "detail": "no Zenoh connection: start the dashboard "
                                                       "with --connect"}), status_code=503)
        try:
            reply = ask_agent(s, mid, what, {**req, "who": who})
        except AgentUnreachable as exc:
            rec = ctx.requests.add(mid, action, who, client, req, "unreachable", str(exc))
            return JSONResponse(views.clean({"ok": False, "outcome": "unreachable", "request": rec,
                                             "detail": str(exc)}), status_code=504)
        ok = bool(reply.get("ok"))
        detail = "" if ok else str(reply.get("error", "refused"))
        rec = ctx.requests.add(mid, action, who, client, req, "done" if ok else "refused", detail,
                               reply)
        log.info("dashboard: %s %s of %s by %s: %s", action, req, mid, who,
                 "done" if ok else f"refused: {detail}")
        return JSONResponse(views.clean({"ok": ok, "outcome": rec["outcome"], "agent": reply,
                                         "request": rec, "detail": detail}),
                            status_code=200 if ok else 409)

    @app.post("/api/machines/{mid}/approve", tags=["actions"],
              summary="Approve a pending recommendation (the agent checks it again, then applies)",
              responses={401: {}, 403: {}, 404: {}, 409: {"description": "the agent refused"},
                         413: {}, 503: {}, 504: {"description": "no agent answered"}})
    def approve(mid: MachineId, body: ApproveRequest,
                client: Annotated[str, Depends(authorised)]):
        """Refused here (409, recorded, not forwarded) when the history shows the
        recommendation superseded by a newer one, already applied/refused/rolled back, or
        computed from other gains than the agent reports now."""
        machine(mid)
        req = body.model_dump()
        st = status_of(mid)
        why = approval.refusal(ctx.store.recommendations(mid), ctx.store.changes(mid), req["rec_id"],
                               st.get("pending") or [], st.get("gains") or {})
        if why is not None:
            who = f"dashboard:{req.pop('who', None) or 'anonymous'}"
            rec = ctx.requests.add(mid, "approve", who, client, req, "refused", why)
            log.info("dashboard: approve %s of %s by %s refused: %s", req, mid, who, why)
            return JSONResponse(views.clean({"ok": False, "outcome": "refused", "request": rec,
                                             "detail": why}), status_code=409)
        return act(mid, "apply", "approve", req, client)

    @app.post("/api/machines/{mid}/capture", tags=["actions"],
              summary="Ask the agent for a capture of one axis (excites the machine)",
              responses={401: {}, 403: {}, 404: {}, 409: {"description": "the agent refused"},
                         413: {}, 503: {}, 504: {"description": "no agent answered"}})
    def capture(mid: MachineId, body: CaptureRequest,
                client: Annotated[str, Depends(authorised)]):
        machine(mid)
        m = ctx.machine_of(mid)
        req = body.model_dump(exclude_none=True)
        req["axis"] = req["axis"].upper()
        if m is not None and req["axis"] not in m.axes:
            raise HTTPException(422, f"{mid} has no axis {req['axis']}; axes: {', '.join(m.axes)}")
        return act(mid, "capture", "capture", req, client)

    return app
