"""The HTTP API on the dashboard's server: the operator's console as JSON, with roles.

Mounted at ``/api/v1`` (its schema at ``/openapi.json``)::

    GET  /api/v1/tasks[?status=S&limit=N]      viewer     the tasks, newest first
    POST /api/v1/tasks                         operator   submit a haul task
    GET  /api/v1/tasks/{task_id}               viewer     its latest status
    POST /api/v1/tasks/{task_id}/cancel        operator   cancel it
    GET  /api/v1/trucks                        viewer     every truck
    POST /api/v1/routes                        viewer     plan a route (a RouteRequest)
    POST /api/v1/terrain/edits                 operator   close, open, raise or lower an area
    GET  /api/v1/terrain/history               viewer     the edits applied
    POST /api/v1/session                       anyone     log in (name, password): a cookie
    GET  /api/v1/session                       anyone     who this request is
    DELETE /api/v1/session                     anyone     log out

Who: ``Authorization: Bearer <token>`` or the session cookie a login sets,
checked against the credentials file (:mod:`dispatcher.credentials`) by an
:class:`Auth`, which the dashboard shares with its own routes: with a
credentials file, its live view (``/events``, ``/api/state``,
``/terrain.png``) needs the same login or token, any role. Without
a credentials file every request is an anonymous viewer: reads work, actions
are refused (403), so a dashboard started without one stays read-only. With
one, a request without valid credentials gets 401 and one without the role
403; either changes nothing.

A request carrying the session cookie that changes something (POST, DELETE)
must also carry the session's CSRF token in ``X-CSRF-Token`` (given at login
and by ``GET /session``); the cookie is ``HttpOnly`` and ``SameSite=Strict``.
Bearer requests need no CSRF token (a browser never adds that header itself).

Every error is the protocol's :class:`~dispatcher.protocol.Error` as JSON
(``code``, ``message``, ``field``) with an HTTP status by code
(:data:`HTTP_STATUS`): never a traceback. Request bodies are JSON, at most
:data:`MAX_BODY` bytes (413 past it), validated by the same pydantic models
as the wire (400 with the field).

The actions go to the dispatchers over the dashboard's own bus through
:class:`~dispatcher.client.ConsoleClient`, which waits for their answers
(bounded): handlers are plain functions, run by FastAPI on its thread pool.
"""

# no ``from __future__ import annotations``: FastAPI reads the handlers' annotations at run
# time, and the role dependencies (Viewer, Operator) are local to create_api
import math
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from fastapi import Depends, FastAPI, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import HTTPConnection
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from dispatcher.client import ConsoleClient, Edit
from dispatcher.credentials import Credentials, Identity
from dispatcher.errors import DispatchError, to_error
from dispatcher.protocol import (
    Error,
    ErrorCode,
    HaulTask,
    Point,
    Region,
    Route,
    RouteRequest,
    TaskState,
    TaskStatus,
    TerrainHistory,
    TerrainOp,
    TerrainUpdate,
    TruckInfo,
    decode,
    encode,
)
from dispatcher.protocol.messages import Id, PayloadT
from planner.errors import PlannerError

__all__ = ["HTTP_STATUS", "MAX_BODY", "SESSION_COOKIE", "Auth", "Sessions", "create_api",
           "error_response"]

MAX_BODY = 64 * 1024
"""Bytes of a request body, at most."""
SESSION_COOKIE = "pitdispatch_session"
SESSION_S = 8 * 3600.0
"""A login lasts a shift."""
MAX_SESSIONS = 10_000
CIRCLE_SIDES = 64

HTTP_STATUS: dict[ErrorCode, int] = {
    ErrorCode.BAD_REQUEST: 400, ErrorCode.UNAUTHORIZED: 401, ErrorCode.FORBIDDEN: 403,
    ErrorCode.UNKNOWN_TASK: 404, ErrorCode.NOT_FOUND: 404, ErrorCode.CONFLICT: 409,
    ErrorCode.CANCELLED: 409, ErrorCode.UNKNOWN_LOCATION: 422, ErrorCode.OUT_OF_BOUNDS: 422,
    ErrorCode.START_BLOCKED: 422, ErrorCode.GOAL_BLOCKED: 422, ErrorCode.UNREACHABLE: 422,
    ErrorCode.OVERLOADED: 429, ErrorCode.INTERNAL: 500, ErrorCode.UNAVAILABLE: 503,
    ErrorCode.TIMEOUT: 504,
}
"""The HTTP status of each wire error code."""


class ApiError(Exception):
    """An error answered as the protocol's Error with ``status``."""

    def __init__(self, code: ErrorCode, message: str, *, status: int | None = None,
                 field: str | None = None) -> None:
        super().__init__(message)
        self.error = Error(code=code, message=message, field=field)
        self.status = status or HTTP_STATUS.get(code, 400)


def error_response(error: Error, status: int) -> JSONResponse:
    """``error`` as the JSON body of an HTTP ``status`` answer (never cached)."""
    return JSONResponse(error.model_dump(mode="json", exclude_none=True), status_code=status,
                        headers={"Cache-Control": "no-store"})


# -- bodies ---------------------------------------------------------------------------------
class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TaskIn(_Body):
    """A haul task to submit; ``task_id`` is made up when left out."""

    task_id: Id | None = None
    origin: Point
    destination: Point
    truck_id: Id | None = None
    payload_t: PayloadT = 0.0
    priority: int = Field(default=0, ge=0, le=100)


class CancelIn(_Body):
    reason: str | None = Field(default=None, max_length=500)


class Circle(_Body):
    """A circle in world metres (made a 64-sided polygon)."""

    x: float = Field(allow_inf_nan=False)
    y: float = Field(allow_inf_nan=False)
    r: float = Field(gt=0, le=1e5, allow_inf_nan=False)


class EditIn(_Body):
    """An area (a circle or a polygon, world metres) and what to do to it."""

    action: Literal["close", "open", "raise", "lower"]
    circle: Circle | None = None
    polygon: list[tuple[float, float]] | None = Field(default=None, min_length=3,
                                                      max_length=1000)
    by_m: float | None = Field(default=None, gt=0, le=1e4, allow_inf_nan=False)
    update_id: Id | None = None

    def update(self, origin: tuple[float, float], cell: tuple[float, float]) -> TerrainUpdate:
        if (self.circle is None) == (self.polygon is None):
            raise ApiError(ErrorCode.BAD_REQUEST, "give exactly one of circle or polygon",
                           field="circle")
        if (self.action in ("raise", "lower")) != (self.by_m is not None):
            raise ApiError(ErrorCode.BAD_REQUEST, "by_m is required by raise and lower and "
                           "allowed for nothing else", field="by_m")
        if self.circle is not None:
            c = self.circle
            pts = [(c.x + c.r * math.cos(2 * math.pi * i / CIRCLE_SIDES),
                    c.y + c.r * math.sin(2 * math.pi * i / CIRCLE_SIDES))
                   for i in range(CIRCLE_SIDES)]
        else:
            pts = list(self.polygon or ())
        if not all(math.isfinite(v) for p in pts for v in p):
            raise ApiError(ErrorCode.BAD_REQUEST, "vertices must be finite", field="polygon")
        region = Region(polygon=tuple(((x - origin[0]) / cell[0], (y - origin[1]) / cell[1])
                                      for x, y in pts))
        op = {"close": "block", "open": "unblock", "raise": "add_z", "lower": "add_z"}[self.action]
        z = None if self.by_m is None else (self.by_m if self.action == "raise" else -self.by_m)
        update_id = self.update_id or f"{self.action}-{secrets.token_hex(6)}"
        return TerrainUpdate(update_id=update_id, ops=(TerrainOp(op=op, region=region, z_m=z),))  # type: ignore[arg-type]


class LoginIn(_Body):
    name: str = Field(min_length=1, max_length=64)
    password: str = Field(min_length=1, max_length=1024)


class SessionOut(BaseModel):
    name: str
    role: str
    kind: str
    csrf_token: str | None = None


# -- sessions -------------------------------------------------------------------------------
@dataclass
class _Session:
    identity: Identity
    csrf: str
    expires: float


class Sessions:
    """Logged-in browsers: random ids, bounded, expiring (in memory: a restart logs out)."""

    def __init__(self, ttl_s: float = SESSION_S, max_sessions: int = MAX_SESSIONS) -> None:
        self.ttl_s = ttl_s
        self.max_sessions = max_sessions
        self._lock = threading.Lock()
        self._by_id: OrderedDict[str, _Session] = OrderedDict()

    def new(self, identity: Identity) -> tuple[str, _Session]:
        sid = secrets.token_urlsafe(32)
        s = _Session(identity, secrets.token_urlsafe(24), time.monotonic() + self.ttl_s)
        with self._lock:
            self._by_id[sid] = s
            while len(self._by_id) > self.max_sessions:
                self._by_id.popitem(last=False)  # the oldest login goes
        return sid, s

    def get(self, sid: str | None) -> _Session | None:
        if not sid:
            return None
        with self._lock:
            s = self._by_id.get(sid)
            if s is not None and s.expires < time.monotonic():
                del self._by_id[sid]
                return None
            return s

    def drop(self, sid: str | None) -> None:
        with self._lock:
            self._by_id.pop(sid or "", None)


# -- who a request is -----------------------------------------------------------------------
class Auth:
    """Who a request is: a bearer token or a login's session cookie, against ``credentials``.

    Made once per dashboard and shared by the API (which logs in, out, and checks roles)
    and the dashboard's own routes (which only ask :meth:`identify`), so one login opens
    both. Without a credentials file every request is an anonymous viewer.
    """

    def __init__(self, credentials: Credentials | None, sessions: Sessions | None = None) -> None:
        self.credentials = credentials
        self.sessions = sessions if sessions is not None else Sessions()

    def who(self, request: HTTPConnection) -> tuple[Identity, _Session | None]:
        """The request's identity and its session (None for a token or an anonymous viewer).

        Raises
        ------
        ApiError
            ``unauthorized``: a malformed Authorization header, an unknown token, or (with
            a credentials file) neither a token nor a live session.
        """
        auth = request.headers.get("authorization")
        if auth is not None:
            scheme, _, token = auth.partition(" ")
            if scheme.lower() != "bearer" or not token.strip():
                raise ApiError(ErrorCode.UNAUTHORIZED, "Authorization must be 'Bearer <token>'")
            identity = self.credentials.token(token.strip()) if self.credentials else None
            if identity is None:
                raise ApiError(ErrorCode.UNAUTHORIZED, "unknown token")
            return identity, None
        s = self.sessions.get(request.cookies.get(SESSION_COOKIE))
        if s is not None:
            return s.identity, s
        if self.credentials is None:
            return Identity("anonymous", "viewer", "anonymous"), None
        raise ApiError(ErrorCode.UNAUTHORIZED, "log in (POST /api/v1/session) or send "
                                               "'Authorization: Bearer <token>'")

    def identify(self, request: HTTPConnection) -> Identity | None:
        """The request's identity, or None where :meth:`who` would refuse it."""
        try:
            return self.who(request)[0]
        except ApiError:
            return None


# -- the body limit -------------------------------------------------------------------------
class BodyLimit:
    """ASGI middleware: a body past ``limit`` bytes is refused 413 before it is read whole."""

    def __init__(self, app: ASGIApp, limit: int = MAX_BODY) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        too_big = error_response(Error(code=ErrorCode.BAD_REQUEST, message=(
            f"the request body is larger than {self.limit} bytes")), 413)
        if declared is not None and (not declared.isdigit() or int(declared) > self.limit):
            await too_big(scope, receive, send)
            return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _TooBig
            return message

        try:
            await self.app(scope, limited, send)
        except _TooBig:
            await too_big(scope, receive, send)


class _TooBig(Exception):
    pass


# -- the app --------------------------------------------------------------------------------
def create_api(client: ConsoleClient, site: Any | None, credentials: Credentials | None, *,
               secure_cookie: bool = False, auth: Auth | None = None) -> FastAPI:
    """The API app over ``client`` (mount it at ``/api/v1``).

    ``site`` (a :class:`dispatcher.site.Site`) places terrain edits in world
    metres on its grid; without one, terrain edits are refused.
    ``secure_cookie``: mark the session cookie ``Secure`` (behind HTTPS).
    ``auth``: who requests are (its logins are kept there); None: one of its own over
    ``credentials``. Pass the one the dashboard's routes ask, so a login opens both.
    """
    if auth is None:
        auth = Auth(credentials)
    elif auth.credentials is not credentials:
        raise ValueError("auth checks another credentials file than the one given")
    sessions, who = auth.sessions, auth.who
    api = FastAPI(title="pitdispatch", version="1", docs_url=None, redoc_url=None,
                  openapi_url="/openapi.json",
                  description="The operator's console of a pitdispatch site. Errors are the "
                              "protocol's Error (code, message, field).")

    @api.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc.error, exc.status)

    @api.exception_handler(DispatchError)
    async def _dispatch_error(request: Request, exc: DispatchError) -> JSONResponse:
        err = to_error(exc)
        return error_response(err, HTTP_STATUS.get(err.code, 400))

    @api.exception_handler(PlannerError)
    async def _planner_error(request: Request, exc: PlannerError) -> JSONResponse:
        err = to_error(exc)
        return error_response(err, HTTP_STATUS.get(err.code, 400))

    @api.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0] if errors else {"loc": (), "msg": "invalid request"}
        loc = [str(p) for p in first.get("loc", ()) if p not in ("body", "query", "path")]
        field = ".".join(loc) or None
        if first.get("type") == "json_invalid":
            msg = "the body is not valid JSON"
        else:
            msg = f"{field + ': ' if field else ''}{first.get('msg', 'invalid')}"
        return error_response(Error(code=ErrorCode.BAD_REQUEST, message=msg[:2000],
                                     field=field), 400)

    @api.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {401: ErrorCode.UNAUTHORIZED, 403: ErrorCode.FORBIDDEN,
                404: ErrorCode.NOT_FOUND}.get(exc.status_code, ErrorCode.BAD_REQUEST)
        return error_response(Error(code=code, message=str(exc.detail)), exc.status_code)

    @api.exception_handler(Exception)
    async def _bug(request: Request, exc: Exception) -> JSONResponse:
        return error_response(to_error(exc, context=f"HTTP {request.url.path}"), 500)

    def needs(role: Literal["viewer", "operator"]) -> Callable[[Request], Awaitable[Identity]]:
        async def check(request: Request) -> Identity:
            identity, session = who(request)
            if not identity.may(role):
                why = ("the dashboard runs without a credentials file: actions are off"
                       if identity.kind == "anonymous" else
                       f"{identity.name} is a {identity.role}; this needs the {role} role")
                raise ApiError(ErrorCode.FORBIDDEN, why)
            if session is not None and request.method not in ("GET", "HEAD", "OPTIONS"):
                sent = request.headers.get("x-csrf-token", "")
                if not secrets.compare_digest(sent, session.csrf):
                    raise ApiError(ErrorCode.FORBIDDEN, "missing or wrong X-CSRF-Token for "
                                                        "this session")
            return identity
        return check

    Viewer = Annotated[Identity, Depends(needs("viewer"))]
    Operator = Annotated[Identity, Depends(needs("operator"))]

    @api.get("/tasks", response_model=list[TaskStatus], summary="the tasks, newest first")
    def list_tasks(_: Viewer, status: Annotated[list[TaskState] | None, Query()] = None,
                   limit: Annotated[int, Query(ge=1, le=5000)] = 100) -> list[TaskStatus]:
        return client.tasks(status or (), limit)

    @api.post("/tasks", response_model=TaskStatus, status_code=201,
              summary="submit a haul task; its first status")
    def submit(body: TaskIn, _: Operator) -> TaskStatus:
        task_id = body.task_id or f"task-{secrets.token_hex(6)}"
        task = HaulTask(task_id=task_id, origin=body.origin, destination=body.destination,
                        truck_id=body.truck_id, payload_t=body.payload_t,
                        priority=body.priority)
        status = client.submit(task, site.terrain if site is not None else None)
        if status.status == "failed" and status.error is not None:
            raise ApiError(status.error.code, status.error.message, field=status.error.field)
        return status

    @api.get("/tasks/{task_id}", response_model=TaskStatus, summary="a task's latest status")
    def task_status(task_id: Id, _: Viewer) -> TaskStatus:
        return client.status(task_id)

    @api.post("/tasks/{task_id}/cancel", response_model=TaskStatus,
              summary="cancel a task; its truck stops")
    def cancel(task_id: Id, _: Operator, body: CancelIn | None = None) -> TaskStatus:
        return client.cancel(task_id, body.reason if body else None)

    @api.get("/trucks", response_model=list[TruckInfo], summary="every truck")
    def trucks(_: Viewer) -> list[TruckInfo]:
        return client.trucks()

    @api.post("/routes", response_model=Route, summary="plan a route")
    def route(body: RouteRequest, _: Viewer) -> Any:
        replies = client.bus.get(client.keys.plan(), encode(body),
                                 timeout_s=client.timeout_s)
        answers = [r for r in replies if r.ok or r.payload != b"Timeout"]
        if not answers:
            raise ApiError(ErrorCode.TIMEOUT, "no dispatcher answered the route request")
        if not answers[0].ok:
            err = decode(Error, answers[0].payload)
            raise ApiError(err.code, err.message, field=err.field)
        return Response(answers[0].payload, media_type="application/json")

    @api.post("/terrain/edits", response_model=Edit, summary="close, open, raise or lower "
                                                               "an area; who was re-routed")
    def edit(body: EditIn, _: Operator) -> Edit:
        if site is None:
            raise ApiError(ErrorCode.BAD_REQUEST, "this dashboard has no site: no terrain edits")
        t = site.terrain
        try:
            update = body.update(t.origin, (t.cell_x, t.cell_y))
        except ValidationError as exc:
            err = to_error(exc)
            raise ApiError(err.code, err.message, field=err.field) from None
        result = client.edit_terrain(update)
        failed = next((o for o in result.outcomes if o.outcome == "failed"), None)
        if failed is not None and failed.error is not None:
            raise ApiError(failed.error.code, failed.error.message, field=failed.error.field)
        return result

    @api.get("/terrain/history", response_model=TerrainHistory, summary="the edits applied")
    def history(_: Viewer) -> TerrainHistory:
        return client.terrain_history()

    @api.post("/session", response_model=SessionOut, summary="log in")
    def login(body: LoginIn, response: Response) -> SessionOut:
        identity = credentials.login(body.name, body.password) if credentials else None
        if identity is None:
            raise ApiError(ErrorCode.UNAUTHORIZED, "wrong name or password")
        sid, s = sessions.new(identity)
        response.set_cookie(SESSION_COOKIE, sid, max_age=int(SESSION_S), httponly=True,
                            samesite="strict", secure=secure_cookie, path="/")
        return SessionOut(name=identity.name, role=identity.role, kind=identity.kind,
                          csrf_token=s.csrf)

    @api.get("/session", response_model=SessionOut, summary="who this request is")
    def whoami(request: Request) -> SessionOut:
        identity, s = who(request)
        return SessionOut(name=identity.name, role=identity.role, kind=identity.kind,
                          csrf_token=s.csrf if s else None)

    @api.delete("/session", status_code=204, summary="log out")
    def logout(request: Request) -> Response:
        _, s = who(request)
        if s is not None:
            sent = request.headers.get("x-csrf-token", "")
            if not secrets.compare_digest(sent, s.csrf):
                raise ApiError(ErrorCode.FORBIDDEN, "missing or wrong X-CSRF-Token")
            sessions.drop(request.cookies.get(SESSION_COOKIE))
        response = Response(status_code=204)
        response.delete_cookie(SESSION_COOKIE, path="/")
        return response

    return api
