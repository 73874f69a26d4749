"""The console's HTTP side (aiohttp, on the campaign's own loop): the page, the JSON API, the event
stream and the report; every other path is 404 (docs/web-console.md).

Security: bound to 127.0.0.1 the console needs no token; on any other address every request needs the
token made at start (``Authorization: Bearer``, or ``?token=`` once on the page, which sets an HttpOnly,
SameSite=Strict cookie), and a control request needs the header itself, so that a cookie alone never
controls. On every address a control request (POST) needs ``X-Fogcal-Control`` and a same-origin
``Origin`` (or none), so that a page of another site cannot post one.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import secrets
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

import orjson
from aiohttp import web

from orchestrator.campaign_dir import CampaignDir, write_secret
from orchestrator.web.bind import Listener
from orchestrator.web.operator import WebOperator

# The page's pushes: at most this often in wall time, coalesced (only when the state moved).
PUSH_PERIOD_S = 0.5
# At the end, how long the server waits for open pages to get the final event before it stops.
FINAL_EVENT_GRACE_S = 2.0
COOKIE = "fogcal_token"
CONTROL_HEADER = "X-Fogcal-Control"
ASSETS = {"console.js": "text/javascript", "console.css": "text/css"}
TOKEN_PLACEHOLDER = "<!--fogcal-token-->"
SECURITY_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Content-Security-Policy": (
        "default-src 'self'; img-src 'self' data:; script-src 'self'; style-src 'self'; "
        "connect-src 'self'; frame-ancestors 'none'; form-action 'none'; base-uri 'none'"
    ),
}


def _asset(name: str) -> bytes:
    return (files("orchestrator.web") / "static" / name).read_bytes()


@dataclass
class Controls:
    """What the control requests do in a live console (``fogcal serve`` has none: it is read-only)."""

    pause: Callable[[], str | None]
    resume: Callable[[], str | None]
    stop: Callable[[], str | None]


class Console:
    """The server of one campaign directory: ``snapshot()`` is the state, ``version()`` moves when it
    may have changed, and the state's ``final`` says the campaign's stream has ended."""

    def __init__(
        self,
        listener: Listener,
        directory: Path,
        snapshot: Callable[[], dict[str, Any]],
        version: Callable[[], int],
        *,
        controls: Controls | None = None,
        operator: WebOperator | None = None,
        say: Callable[[str], None] = lambda line: None,
    ) -> None:
        self._listener = listener
        self._files = CampaignDir(directory)
        self._snapshot = snapshot
        self._version = version
        self._controls = controls
        self._operator = operator
        self._say = say
        self._token = secrets.token_urlsafe(32) if listener.bind.needs_token else None
        self._runner: web.AppRunner | None = None
        self._streams: set[asyncio.Task[Any]] = set()
        self._closing = asyncio.Event()
        self.url = listener.url

    # -- lifecycle ----------------------------------------------------------------------------------

    async def start(self) -> None:
        """Write the token (if any), then listen; say where, and the token once."""
        if self._token is not None:
            write_secret(self._files.web_token, self._token + "\n")
        app = web.Application(middlewares=[self._guard])
        app.router.add_get("/", self._page)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/api/state", self._state)
        app.router.add_get("/api/events", self._events)
        app.router.add_get("/report.html", self._report)
        app.router.add_post("/api/prompts/{prompt_id:.+}/confirm", self._confirm)
        app.router.add_post("/api/pause", self._control("pause"))
        app.router.add_post("/api/resume", self._control("resume"))
        app.router.add_post("/api/stop", self._control("stop"))
        # Signals stay the campaign's (its safe stop); the access log would be one line per push.
        self._runner = web.AppRunner(
            app, handle_signals=False, access_log=None, shutdown_timeout=FINAL_EVENT_GRACE_S
        )
        await self._runner.setup()
        site = web.SockSite(self._runner, self._listener.sock)
        await site.start()
        self._say(f"web console at {self.url}")
        if self._token is not None:
            self._say(f"web console token (also in {self._files.web_token}): {self._token}")

    async def close(self) -> None:
        """Give open pages the final event (bounded), then stop serving and close the socket."""
        self._closing.set()
        if self._streams:
            await asyncio.wait(self._streams, timeout=FINAL_EVENT_GRACE_S)
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None
        self._listener.close()

    # -- the guard ----------------------------------------------------------------------------------

    @web.middleware
    async def _guard(
        self, request: web.Request, handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
    ) -> web.StreamResponse:
        if self._token is not None:
            by_header = _same(_bearer(request), self._token)
            by_query = _same(request.query.get("token"), self._token)
            if request.method == "GET" and request.path == "/" and by_query:
                # The token leaves the address bar (and the history) at once, kept in the cookie.
                redirect = web.HTTPSeeOther("/")
                redirect.set_cookie(COOKIE, self._token, httponly=True, samesite="Strict", path="/")
                raise redirect
            by_cookie = request.method == "GET" and _same(request.cookies.get(COOKIE), self._token)
            if not (by_header or by_cookie):
                return _error(401, "the console needs its token (docs/web-console.md)")
        if request.method == "POST":
            if request.headers.get(CONTROL_HEADER) is None:
                return _error(403, f"a control request needs the {CONTROL_HEADER} header")
            origin = request.headers.get("Origin")
            if origin is not None and origin != f"{request.scheme}://{request.host}":
                return _error(403, "a control request must come from the console's own page")
        response = await handler(request)
        if not response.prepared:
            # The event stream sent its headers (these among them) when it began.
            response.headers.update(SECURITY_HEADERS)
        return response

    # -- reading ------------------------------------------------------------------------------------

    async def _page(self, request: web.Request) -> web.Response:
        html = _asset("index.html").decode("utf-8")
        meta = "" if self._token is None else f'<meta name="fogcal-token" content="{self._token}">'
        return web.Response(text=html.replace(TOKEN_PLACEHOLDER, meta), content_type="text/html")

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in ASSETS:
            raise web.HTTPNotFound()
        return web.Response(body=_asset(name), content_type=ASSETS[name], charset="utf-8")

    async def _state(self, request: web.Request) -> web.Response:
        return web.Response(body=orjson.dumps(self._snapshot()), content_type="application/json")

    async def _report(self, request: web.Request) -> web.StreamResponse:
        if not self._files.report.is_file():
            raise web.HTTPNotFound()
        return web.FileResponse(self._files.report)

    async def _events(self, request: web.Request) -> web.StreamResponse:
        """Server-Sent Events: ``state`` whenever it moved (at most every PUSH_PERIOD_S), then ``end``."""
        task = asyncio.current_task()
        assert task is not None
        self._streams.add(task)
        response = web.StreamResponse(headers={"Content-Type": "text/event-stream"})
        response.headers.update(SECURITY_HEADERS)
        try:
            await response.prepare(request)
            seen: int | None = None
            sent = b""
            while True:
                closing = self._closing.is_set()
                version = self._version()
                if version != seen or closing:
                    seen = version
                    state = self._snapshot()
                    body = orjson.dumps(state)
                    if body != sent:
                        await response.write(b"event: state\ndata: " + body + b"\n\n")
                        sent = body
                    if state["final"] or closing:
                        await response.write(b"event: end\ndata: {}\n\n")
                        break
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._closing.wait(), PUSH_PERIOD_S)
        except ConnectionResetError:
            pass
        finally:
            self._streams.discard(task)
        return response

    # -- control ------------------------------------------------------------------------------------

    async def _confirm(self, request: web.Request) -> web.Response:
        if self._operator is None:
            return _error(403, "this console answers no prompts (the campaign's operator is not web)")
        prompt_id = request.match_info["prompt_id"]
        if not self._operator.confirm(prompt_id):
            return _error(409, f"prompt {prompt_id!r} is not the one awaited")
        return _ok(f"prompt {prompt_id} confirmed")

    def _control(self, action: str) -> Callable[[web.Request], Awaitable[web.Response]]:
        async def handle(request: web.Request) -> web.Response:
            if self._controls is None:
                return _error(403, "read-only console (fogcal serve): no controls")
            refused = getattr(self._controls, action)()
            return _error(409, refused) if refused else _ok(f"{action} requested")

        return handle


def _bearer(request: web.Request) -> str | None:
    scheme, _, value = request.headers.get("Authorization", "").partition(" ")
    return value.strip() if scheme.lower() == "bearer" else None


def _same(given: str | None, token: str) -> bool:
    return given is not None and hmac.compare_digest(given.encode(), token.encode())


def _ok(message: str) -> web.Response:
    return web.json_response({"ok": True, "message": message})


def _error(status: int, message: str) -> web.Response:
    return web.json_response({"ok": False, "error": message}, status=status, headers=SECURITY_HEADERS)
