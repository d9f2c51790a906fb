"""The console's web application (Starlette): pages, a JSON API, server-sent events, sign-in.

Routes (every one but /login and /static needs a signed-in session):

- pages: ``/`` cells, ``/cells/{cell}`` campaigns, ``/cells/{cell}/campaigns/{id}`` live,
  ``.../results`` the results page, ``.../report.html`` the ``calsvc report`` HTML,
  ``.../files/{cell.urdf|robot.urdf|errors.csv|report.json}``;
- JSON: ``GET /api/cells``, ``/api/cells/{cell}/campaigns``, ``/api/cells/{cell}/campaigns/{id}``;
  ``GET /api/events[?cell=]`` the live stream;
- state-changing (CSRF token required): ``POST /api/cells/{cell}/campaigns`` start,
  ``POST /api/cells/{cell}/campaigns/{id}/{pause|resume|abort}`` (operators only; a viewer gets 403),
  ``POST /api/estop`` (everyone signed in), ``POST /login``, ``POST /logout``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import secrets
import tempfile
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, quote

import anyio.to_thread
from pydantic import ValidationError
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import (
    FileResponse,
    HTMLResponse,
    JSONResponse,
    PlainTextResponse,
    RedirectResponse,
    Response,
    StreamingResponse,
)
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from calsvc.bus import keys
from calsvc.bus.messages import Ack, CampaignAbort, CampaignInfo, CampaignList, CampaignRef, CampaignResults, CellState
from calsvc.bus.messages import CampaignStart as StartRequest
from calsvc.bus.rpc import RpcError
from calsvc.console import pages
from calsvc.console.auth import COOKIE, PRE_COOKIE, Session, Sessions, same_token
from calsvc.console.hub import DROPPED, Hub
from calsvc.console.results import FILES, ReportError, Reports
from calsvc.console.users import User, UsersFileError, load_users, verify_password

log = logging.getLogger("calsvc.console")
STATIC = Path(__file__).with_name("static")
KEEPALIVE = 15.0  # seconds between SSE comments on a quiet stream
USERS_CHECK = 2.0  # seconds between looks at the users file
LOCK_FAILURES, LOCK_WINDOW = 5, 60.0  # failed sign-ins of one name that lock it for the rest of the window
HTTP_OF = {"bad_request": 400, "invalid": 400, "not_found": 404, "conflict": 409, "unavailable": 503,
           "failed": 502, "no_reply": 504}
CSP = ("default-src 'self'; img-src 'self' data:; script-src 'self'; style-src 'self'; connect-src 'self'; "
       "frame-src 'self'; frame-ancestors 'self'; form-action 'self'; base-uri 'none'; object-src 'none'")
REPORT_CSP = "default-src 'none'; img-src 'self' data:; style-src 'unsafe-inline'; frame-ancestors 'self'"


class HttpError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class Console:
    """Everything the routes share."""

    users_file: Path
    mesh: Any  # calsvc.console.mesh.Mesh (or a stand-in with the same methods)
    hub: Hub
    reports: Reports
    secure: bool = False  # TLS: cookies get Secure
    users: dict[str, User] | None = None
    users_mtime: float = 0.0

    def __post_init__(self) -> None:
        self.sessions = Sessions()
        self.failures: dict[str, list[float]] = {}  # user name -> times of failed sign-ins
        self._checked = 0.0
        self.reload_users()

    def check_users(self) -> None:
        """At most every USERS_CHECK seconds: pick up changes of the users file."""
        now = time.monotonic()
        if now - self._checked >= USERS_CHECK:
            self._checked = now
            self.reload_users()

    def locked(self, name: str) -> bool:
        """Too many failed sign-ins for this name lately (LOCK_FAILURES within LOCK_WINDOW s)."""
        now = time.monotonic()
        recent = [t for t in self.failures.get(name, []) if now - t < LOCK_WINDOW]
        self.failures[name] = recent
        if not recent:
            self.failures.pop(name, None)
        return len(recent) >= LOCK_FAILURES

    def failed(self, name: str) -> None:
        if len(self.failures) > 10000:  # names are attacker-chosen: bound the table
            self.failures.clear()
        self.failures.setdefault(name, []).append(time.monotonic())

    def reload_users(self) -> None:
        """Re-read the users file when it changed; a removed user or a changed role signs out."""
        try:
            mtime = self.users_file.stat().st_mtime
        except OSError:
            mtime = -1.0
        if self.users is not None and mtime == self.users_mtime:
            return
        try:
            fresh = load_users(self.users_file)
        except UsersFileError as exc:
            if self.users is None:
                raise
            log.error("users file not reloaded, keeping the previous users: %s", exc)
            return
        for name, old in (self.users or {}).items():
            if name not in fresh or fresh[name].role != old.role:
                self.sessions.end_user(name)
        self.users, self.users_mtime = fresh, mtime


# --- request helpers ----------------------------------------------------------------------------
def _console(request: Request) -> Console:
    console: Console = request.app.state.console
    return console


def _session(request: Request) -> Session | None:
    console = _console(request)
    console.check_users()
    return console.sessions.get(request.cookies.get(COOKIE))


def _origin_ok(request: Request) -> bool:
    origin = request.headers.get("origin")
    if origin is None or origin == "null":
        referer = request.headers.get("referer")
        if referer is None:
            return origin is None  # non-browser clients; the CSRF token still applies
        origin = "/".join(referer.split("/")[:3])
    return origin == f"{request.url.scheme}://{request.headers.get('host', '')}"


def _check_post(request: Request, form_token: str | None = None, operator: bool = False) -> Session:
    session = _session(request)
    if session is None:
        raise HttpError(401, "sign in first")
    if not _origin_ok(request):
        raise HttpError(403, "cross-origin request refused")
    if not same_token(session.csrf, request.headers.get("x-csrf-token") or form_token):
        raise HttpError(403, "missing or wrong CSRF token (reload the page)")
    if operator and session.role != "operator":
        raise HttpError(403, f"{session.user} is a viewer: viewers may not control campaigns")
    return session


def _need_page(request: Request) -> Session | Response:
    session = _session(request)
    if session is None:
        return RedirectResponse(f"/login?next={quote(request.url.path)}", status_code=303)
    return session


def _need_api(request: Request) -> Session:
    session = _session(request)
    if session is None:
        raise HttpError(401, "sign in first")
    return session


def _name(value: str) -> str:
    if not keys.NAME.match(value):
        raise HttpError(404, f"no such cell or campaign: {value!r}")
    return value


def api(fn: Callable[[Request], Awaitable[Response]]) -> Callable[[Request], Awaitable[Response]]:
    """Errors as JSON: HttpError with its status, a daemon's error reply mapped to an HTTP status."""

    async def wrapped(request: Request) -> Response:
        try:
            return await fn(request)
        except HttpError as exc:
            return JSONResponse({"error": str(exc)}, status_code=exc.status)
        except RpcError as exc:
            message = exc.message
            if exc.code == "no_reply":
                message += " (or the mesh's access control denies this console's credentials)"
            return JSONResponse({"error": message, "code": exc.code}, status_code=HTTP_OF.get(exc.code, 502))

    return wrapped


def page(fn: Callable[[Request, Session], Awaitable[Response]]) -> Callable[[Request], Awaitable[Response]]:
    async def wrapped(request: Request) -> Response:
        session = _need_page(request)
        if isinstance(session, Response):
            return session
        try:
            return await fn(request, session)
        except HttpError as exc:
            return HTMLResponse(pages.error(session, "Error", str(exc)), status_code=exc.status)
        except RpcError as exc:
            return HTMLResponse(pages.error(session, "The daemon did not answer", exc.message),
                                status_code=HTTP_OF.get(exc.code, 502))

    return wrapped


# --- sign-in ------------------------------------------------------------------------------------
def _safe_next(value: str | None) -> str:
    return value if value and value.startswith("/") and not value.startswith("//") and "\\" not in value else "/"


def _login_page(request: Request, error: str = "", status: int = 200, next_url: str = "/") -> Response:
    token = secrets.token_urlsafe(32)
    response = HTMLResponse(pages.login(error, token, next_url), status_code=status)
    response.set_cookie(PRE_COOKIE, token, httponly=True, samesite="strict", secure=_console(request).secure,
                        max_age=3600, path="/login")
    return response


async def login_get(request: Request) -> Response:
    return _login_page(request, next_url=_safe_next(request.query_params.get("next")))


async def login_post(request: Request) -> Response:
    console = _console(request)
    form = {k: v[0] for k, v in parse_qs((await request.body()).decode("utf-8", "replace")).items()}
    next_url = _safe_next(form.get("next"))
    if not _origin_ok(request) or not same_token(request.cookies.get(PRE_COOKIE, ""), form.get("csrf")):
        return _login_page(request, "the sign-in form expired; try again", 403, next_url)
    await anyio.to_thread.run_sync(console.reload_users)
    assert console.users is not None
    name = form.get("user", "")[:64]
    if console.locked(name):
        log.warning("sign-in of %r refused: %d failures within %g s", name, LOCK_FAILURES, LOCK_WINDOW)
        return _login_page(request, f"too many failed sign-ins for {name}: wait a minute", 429, next_url)
    user = console.users.get(name)
    password = form.get("password", "")
    ok = await anyio.to_thread.run_sync(lambda: verify_password(user, password))
    if not ok or user is None:
        console.failed(name)
        await asyncio.sleep(0.5)
        log.warning("sign-in refused for %r", name)
        return _login_page(request, "wrong user name or password", 401, next_url)
    console.failures.pop(name, None)
    sid, _session = console.sessions.create(user.name, user.role)
    log.info("%s signed in (%s)", user.name, user.role)
    response = RedirectResponse(next_url, status_code=303)
    response.set_cookie(COOKIE, sid, httponly=True, samesite="strict", secure=console.secure, path="/")
    response.delete_cookie(PRE_COOKIE, path="/login")
    return response


async def logout(request: Request) -> Response:
    form = {k: v[0] for k, v in parse_qs((await request.body()).decode("utf-8", "replace")).items()}
    try:
        _check_post(request, form.get("csrf"))
    except HttpError as exc:
        return PlainTextResponse(str(exc), status_code=exc.status)
    _console(request).sessions.end(request.cookies.get(COOKIE))
    response = RedirectResponse("/login", status_code=303)
    response.delete_cookie(COOKIE, path="/")
    return response


# --- pages --------------------------------------------------------------------------------------
@page
async def cells_page(request: Request, session: Session) -> Response:
    return HTMLResponse(pages.cells(session))


@page
async def campaigns_page(request: Request, session: Session) -> Response:
    return HTMLResponse(pages.campaigns(session, _name(request.path_params["cell"])))


@page
async def campaign_page(request: Request, session: Session) -> Response:
    cell, cid = _name(request.path_params["cell"]), _name(request.path_params["campaign"])
    return HTMLResponse(pages.campaign(session, cell, cid))


async def _info(request: Request, cell: str, cid: str) -> CampaignInfo:
    info: CampaignInfo = await _console(request).mesh.call("read", cell, keys.CAMPAIGN_STATUS,
                                                          CampaignRef(campaign=cid), CampaignInfo)
    return info


@page
async def results_page(request: Request, session: Session) -> Response:
    from calsvc.report.html import statistics_table

    console = _console(request)
    cell, cid = _name(request.path_params["cell"]), _name(request.path_params["campaign"])
    res: CampaignResults = await console.mesh.call("read", cell, keys.CAMPAIGN_RESULTS, CampaignRef(campaign=cid),
                                                   CampaignResults, timeout=30.0)
    info = res.campaign
    reachable = console.reports.reachable(info.result_dir)
    files = {name: console.reports.file(info.result_dir, name) is not None for name in FILES}
    note = ""
    if info.result_dir is None:
        note = ("this campaign has no result directory" + (": it was not identified" if info.status == "done" else
                f" (it is {info.status})"))
    elif reachable is None:
        note = (f"the result directory {info.result_dir} is on the daemon's host and not reachable from the console's; "
                "run the console on the cell PC (or mount the state directory at the same path) for the report and "
                "downloads")
    report = f"/cells/{cell}/campaigns/{cid}/report.html" if reachable is not None else None
    # Without the report (its first table is this one), the statistics the daemon sent over the bus.
    stats = statistics_table(res.report) if report is None and res.report and "statistics" in res.report else ""
    return HTMLResponse(pages.results(session, cell, info, files, report, note, stats))


async def report_html(request: Request) -> Response:
    session = _session(request)
    if session is None:
        return PlainTextResponse("sign in first", status_code=401)
    console = _console(request)
    cell, cid = _name(request.path_params["cell"]), _name(request.path_params["campaign"])
    try:
        info = await _info(request, cell, cid)
        if info.result_dir is None:
            return PlainTextResponse(f"campaign {cid} has no result directory", status_code=404)
        path = await console.reports.render(cell, cid, info.result_dir)
    except RpcError as exc:
        return PlainTextResponse(exc.message, status_code=HTTP_OF.get(exc.code, 502))
    except ReportError as exc:
        return PlainTextResponse(str(exc), status_code=404)
    response = FileResponse(path, media_type="text/html")
    response.headers["content-security-policy"] = REPORT_CSP
    return response


async def result_file(request: Request) -> Response:
    session = _session(request)
    if session is None:
        return PlainTextResponse("sign in first", status_code=401)
    cell, cid, name = (_name(request.path_params["cell"]), _name(request.path_params["campaign"]),
                       request.path_params["name"])
    if name not in FILES:
        return PlainTextResponse(f"no such file: {name} (files: {', '.join(FILES)})", status_code=404)
    try:
        info = await _info(request, cell, cid)
    except RpcError as exc:
        return PlainTextResponse(exc.message, status_code=HTTP_OF.get(exc.code, 502))
    path = _console(request).reports.file(info.result_dir, name)
    if path is None:
        return PlainTextResponse(f"campaign {cid}: {name} is not available here", status_code=404)
    return FileResponse(path, media_type=FILES[name], filename=f"{cid}-{name}")


FIGURE = re.compile(r"^report-[a-z0-9-]+\.png$")


async def report_figure(request: Request) -> Response:
    """A figure of a rendered report (its caption links the PNG beside the HTML)."""
    if _session(request) is None:
        return PlainTextResponse("sign in first", status_code=401)
    cell, cid, name = (_name(request.path_params["cell"]), _name(request.path_params["campaign"]),
                       request.path_params["name"])
    path = _console(request).reports.cache / cell / cid / name
    if not FIGURE.match(name) or not path.is_file():
        return PlainTextResponse(f"no such figure: {name}", status_code=404)
    return FileResponse(path, media_type="image/png")


# --- JSON API -----------------------------------------------------------------------------------
@api
async def api_cells(request: Request) -> Response:
    _need_api(request)
    console = _console(request)
    alive = await console.mesh.alive_cells()

    async def one(cell: str) -> dict[str, Any]:
        try:
            state = await console.mesh.call("read", cell, keys.STATUS, None, CellState, timeout=5.0)
            return {"cell": cell, "alive": sorted(alive[cell]), "state": state.model_dump(), "error": ""}
        except RpcError as exc:
            return {"cell": cell, "alive": sorted(alive[cell]), "state": None, "error": exc.message}

    out = await asyncio.gather(*(one(c) for c in sorted(alive)))
    return JSONResponse({"cells": list(out)})


@api
async def api_campaigns(request: Request) -> Response:
    _need_api(request)
    cell = _name(request.path_params["cell"])
    listing = await _console(request).mesh.call("read", cell, keys.CAMPAIGN_LIST, None, CampaignList)
    return JSONResponse(json.loads(listing.model_dump_json()))


@api
async def api_campaign(request: Request) -> Response:
    _need_api(request)
    console = _console(request)
    cell, cid = _name(request.path_params["cell"]), _name(request.path_params["campaign"])
    res = await console.mesh.call("read", cell, keys.CAMPAIGN_RESULTS, CampaignRef(campaign=cid), CampaignResults,
                                  timeout=30.0)
    body = json.loads(res.model_dump_json(exclude={"report"}))
    body["history"] = console.hub.history.get(cid, [])
    state = console.hub.states.get(cell)
    body["state"] = json.loads(state) if state else None
    return JSONResponse(body)


def start_request(form: dict[str, Any]) -> StartRequest:
    """The campaign request of the start form: the form becomes ``calsvc campaign start`` arguments,
    parsed by the CLI's own parser and built by its own builder (the same checks, the same errors)."""
    from calsvc.cli.main import UsageError, build_parser
    from calsvc.cli.service import start_request as cli_start_request

    def integer(name: str, default: int | None) -> int | None:
        value = form.get(name, default)
        if value is None or value == "":
            return default
        if isinstance(value, bool) or not isinstance(value, int | str):
            raise HttpError(400, f"{name}: must be an integer")
        try:
            return int(value)
        except ValueError:
            raise HttpError(400, f"{name}: must be an integer, not {value!r}") from None

    plan = form.get("plan", "motta")
    if plan not in ("motta", "random", "file"):
        raise HttpError(400, f"plan: must be motta, random or file, not {plan!r}")
    argv = ["campaign", "start", "--plan", plan]
    for name, flag, default in (("count", "--count", 100), ("validation", "--validation", 30), ("seed", "--seed", 0),
                                ("verify", "--verify", 0), ("iso9283", "--iso9283", None)):
        value = integer(name, default)
        if value is not None:
            argv += [flag, str(value)]
    if not form.get("identify", True):
        argv.append("--no-identify")
    with tempfile.TemporaryDirectory(prefix="calsvc-console-") as tmp:
        for field, flag, what in (("poses", "--poses", "pose file (CSV q1..qN[,set][,region])"),
                                  ("targets", "--targets", "targets file (CSV x,y,z[,qx,qy,qz,qw][,region])")):
            text, filename = form.get(f"{field}_csv"), str(form.get(f"{field}_name") or f"{field}.csv")
            if field == "poses" and plan == "file" and (not isinstance(text, str) or not text.strip()):
                raise HttpError(400, f"plan file: choose a {what}")
            if isinstance(text, str) and text.strip() and (field == "targets" or plan == "file"):
                path = Path(tmp) / field / (Path(filename).name or f"{field}.csv")
                path.parent.mkdir()
                path.write_text(text)
                argv += [flag, str(path)]
        args = build_parser(argv).parse_args(argv)
        try:
            request = cli_start_request(args)
        except UsageError as exc:
            raise HttpError(400, re.sub(re.escape(tmp) + r"/\w+/", "", str(exc))) from None
        except ValidationError as exc:
            err = exc.errors()[0]
            raise HttpError(400, f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}") from None
    name = form.get("name") or ""
    if not isinstance(name, str) or len(name) > 200:
        raise HttpError(400, "name: text of at most 200 characters")
    start: StartRequest = request.model_copy(update={"name": name.strip()})
    return start


async def _json_body(request: Request) -> dict[str, Any]:
    raw = await request.body()
    if len(raw) > 20_000_000:
        raise HttpError(413, "request too large")
    try:
        body = json.loads(raw or b"{}")
    except ValueError:
        raise HttpError(400, "the request body is not JSON") from None
    if not isinstance(body, dict):
        raise HttpError(400, "the request body must be a JSON object")
    return body


@api
async def api_start(request: Request) -> Response:
    session = _check_post(request, operator=True)
    cell = _name(request.path_params["cell"])
    start = start_request(await _json_body(request))
    info = await _console(request).mesh.call("control", cell, keys.CAMPAIGN_START, start, CampaignInfo, timeout=60.0)
    log.info("%s started campaign %s on %s", session.user, info.id, cell)
    return JSONResponse(json.loads(info.model_dump_json()))


@api
async def api_control(request: Request) -> Response:
    session = _check_post(request, operator=True)
    cell, cid, verb = (_name(request.path_params["cell"]), _name(request.path_params["campaign"]),
                       request.path_params["verb"])
    suffix = {"pause": keys.CAMPAIGN_PAUSE, "resume": keys.CAMPAIGN_RESUME, "abort": keys.CAMPAIGN_ABORT}.get(verb)
    if suffix is None:
        raise HttpError(404, f"no such control: {verb}")
    ref = (CampaignAbort(campaign=cid, reason=f"aborted by {session.user} from the console") if verb == "abort"
           else CampaignRef(campaign=cid))
    info = await _console(request).mesh.call("control", cell, suffix, ref, CampaignInfo, timeout=40.0)
    log.info("%s: %s campaign %s on %s", session.user, verb, cid, cell)
    return JSONResponse(json.loads(info.model_dump_json()))


@api
async def api_estop(request: Request) -> Response:
    session = _check_post(request)
    console = _console(request)
    body = await _json_body(request)
    cells = body.get("cells")
    if cells is None:
        cells = sorted(await console.mesh.alive_cells())
    if not isinstance(cells, list) or not all(isinstance(c, str) and keys.NAME.match(c) for c in cells):
        raise HttpError(400, "cells: a list of cell names")
    log.warning("E-STOP by %s: %s", session.user, ", ".join(cells) or "no cells alive")

    async def one(cell: str) -> dict[str, Any]:
        try:
            ack = await console.mesh.call("estop", cell, keys.ESTOP, None, Ack, timeout=5.0)
            return {"cell": cell, "ok": ack.ok, "message": ack.message}
        except RpcError as exc:
            return {"cell": cell, "ok": False, "message": exc.message}

    out = list(await asyncio.gather(*(one(c) for c in cells)))
    ok = bool(out) and all(r["ok"] for r in out)
    return JSONResponse({"ok": ok, "cells": out}, status_code=200 if ok else 502)


async def events(request: Request) -> Response:
    if _session(request) is None:
        return PlainTextResponse("sign in first", status_code=401)
    hub = _console(request).hub
    cell = request.query_params.get("cell") or None
    if cell is not None and not keys.NAME.match(cell):
        return PlainTextResponse("bad cell name", status_code=400)
    sub = hub.subscribe(cell)

    async def stream() -> AsyncIterator[str]:
        try:
            yield "retry: 2000\nevent: hello\ndata: {}\n\n"
            while True:
                try:
                    event = await asyncio.wait_for(sub.queue.get(), timeout=KEEPALIVE)
                except TimeoutError:
                    yield ": keepalive\n\n"
                    continue
                # Whatever else is queued goes out in the same write: fewer, larger writes under load.
                batch = [event]
                while not sub.queue.empty() and len(batch) < 64:
                    batch.append(sub.queue.get_nowait())
                chunk = "".join(f"event: {e.kind}\ndata: {e.data}\n\n" for e in batch if e is not DROPPED)
                if chunk:
                    yield chunk
                if DROPPED in batch:
                    return
        finally:
            hub.unsubscribe(sub)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"cache-control": "no-store", "x-accel-buffering": "no"})


async def health(request: Request) -> Response:
    return JSONResponse({"ok": True, **_console(request).hub.stats()})


# --- the application ----------------------------------------------------------------------------
class SecurityHeaders:
    """Headers on every response: CSP (only the console's own files), no sniffing, no caching of pages."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        static = scope["path"].startswith("/static/")

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                names = {k.lower() for k, _ in headers}
                extra = {b"content-security-policy": CSP.encode(), b"x-content-type-options": b"nosniff",
                         b"referrer-policy": b"same-origin", b"x-frame-options": b"SAMEORIGIN",
                         b"cache-control": b"private, max-age=300" if static else b"no-store"}
                headers += [(k, v) for k, v in extra.items() if k not in names]
                message["headers"] = headers
            await send(message)

        await self.app(scope, receive, with_headers)


def build_app(console: Console) -> Starlette:
    cell = "/cells/{cell}"
    one = cell + "/campaigns/{campaign}"
    routes = [
        Route("/login", login_get, methods=["GET"]), Route("/login", login_post, methods=["POST"]),
        Route("/logout", logout, methods=["POST"]), Route("/healthz", health),
        Route("/", cells_page), Route(cell, campaigns_page), Route(one, campaign_page),
        Route(one + "/results", results_page), Route(one + "/report.html", report_html),
        Route(one + "/files/{name}", result_file), Route(one + "/{name}", report_figure),
        Route("/api/cells", api_cells), Route("/api" + cell + "/campaigns", api_campaigns, methods=["GET"]),
        Route("/api" + cell + "/campaigns", api_start, methods=["POST"]),
        Route("/api" + one, api_campaign), Route("/api" + one + "/{verb}", api_control, methods=["POST"]),
        Route("/api/estop", api_estop, methods=["POST"]), Route("/api/events", events),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]

    async def lifespan(app: Starlette) -> AsyncIterator[None]:
        console.hub.bind(asyncio.get_running_loop())
        yield

    import contextlib

    app = Starlette(routes=routes, lifespan=contextlib.asynccontextmanager(lifespan))
    app.state.console = console
    app.add_middleware(SecurityHeaders)
    return app
