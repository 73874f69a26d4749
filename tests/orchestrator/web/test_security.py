"""The console's security model (docs/web-console.md, "Security"), over real HTTP on loopback: a console
bound to 127.0.0.2 needs its token, a cookie alone never controls, a control request needs
``X-Fogcal-Control`` and a same-origin ``Origin``, and only the served set of paths exists."""

from __future__ import annotations

import stat
from collections.abc import AsyncIterator
from pathlib import Path

import aiohttp
import pytest

from orchestrator.campaign_dir import CampaignDir
from orchestrator.journal import Journal
from orchestrator.web.bind import open_listener
from orchestrator.web.live import LiveConsole
from orchestrator.web.operator import WebOperator
from orchestrator.web.state import CampaignInfo
from procedures.measure.plan import build_plan
from procedures.measure.schema import builtin_procedure_path, load_procedure

CONTROL = {"X-Fogcal-Control": "1"}
OUTSIDE = ("/etc/passwd", "/static/", "/static/../journal.sqlite", "/journal.sqlite", "/data/", "/api")


class Bench:
    """A live console of a new campaign's journal, whose pause and stop requests are recorded."""

    def __init__(self, console: LiveConsole, directory: Path) -> None:
        self.console = console
        self.directory = directory
        self.requests: list[str] = []


@pytest.fixture
async def bench(tmp_path: Path, request: pytest.FixtureRequest) -> AsyncIterator[Bench]:
    host: str = request.param
    procedure = load_procedure(builtin_procedure_path("quick"))
    meta = {
        "procedure_sha256": "0" * 64,
        "station_sha256": "0" * 64,
        "procedure_name": procedure.name,
        "dry_run": True,
        "software_version": "test",
        "created_ns": 0,
    }
    with Journal.create(tmp_path, meta) as journal:
        info = CampaignInfo(tmp_path, procedure.name, "test station", True)
        console = LiveConsole(
            open_listener(f"{host}:0"),
            info,
            build_plan(procedure),
            journal,
            operator=WebOperator(),
            say=lambda line: None,
        )
        result = Bench(console, tmp_path)
        console.attach(table=lambda: None, pause=result.requests.append, stop=result.requests.append)
        await console.start()
        try:
            yield result
        finally:
            await console.close({"ending": "stopped", "text": "test over"})


def token_of(bench: Bench) -> str:
    return CampaignDir(bench.directory).web_token.read_text(encoding="ascii").strip()


@pytest.mark.parametrize("bench", ["127.0.0.2"], indirect=True)
async def test_a_console_beyond_127_0_0_1_needs_its_token(bench: Bench) -> None:
    url = bench.console.server.url
    token_file = CampaignDir(bench.directory).web_token
    assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
    token = token_of(bench)
    bearer = {"Authorization": f"Bearer {token}"}
    async with aiohttp.ClientSession() as session:
        async with session.get(url + "api/state") as r:
            assert r.status == 401
        async with session.get(url + "api/state", headers={"Authorization": "Bearer wrong"}) as r:
            assert r.status == 401
        async with session.get(url + "api/state", headers=bearer) as r:
            assert r.status == 200
            state = await r.json()
            assert state["progress"]["text"] == f"0 of {state['progress']['total']} steps"
        for path in OUTSIDE:
            async with session.get(url.rstrip("/") + path, headers=bearer) as r:
                assert r.status == 404, path
        async with session.get(url + "report.html", headers=bearer) as r:
            assert r.status == 404  # none written yet
        async with session.post(url + "api/stop", headers={**bearer}) as r:
            assert r.status == 403  # no X-Fogcal-Control
        async with session.post(
            url + "api/stop", headers={**bearer, **CONTROL, "Origin": "http://evil.example"}
        ) as r:
            assert r.status == 403
        assert bench.requests == []

    jar = aiohttp.CookieJar(unsafe=True)
    async with aiohttp.ClientSession(cookie_jar=jar) as session:
        async with session.get(url + f"?token={token}", allow_redirects=False) as r:
            assert r.status == 303 and r.headers["Location"] == "/"
            cookie = r.headers["Set-Cookie"]
            assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
        async with session.get(url) as r:
            assert r.status == 200
            assert f'content="{token}"' in await r.text()
        async with session.get(url + "api/state") as r:
            assert r.status == 200
        # The cookie alone reads, but never controls.
        async with session.post(url + "api/stop", headers=CONTROL) as r:
            assert r.status == 401
        assert bench.requests == []
        origin = url.rstrip("/")
        async with session.post(url + "api/pause", headers={**CONTROL, **bearer, "Origin": origin}) as r:
            assert r.status == 200
        assert bench.requests == ["paused at the web console"]


@pytest.mark.parametrize("bench", ["127.0.0.1"], indirect=True)
async def test_on_127_0_0_1_no_token_but_a_control_needs_its_header(bench: Bench) -> None:
    url = bench.console.server.url
    assert not CampaignDir(bench.directory).web_token.exists()
    async with aiohttp.ClientSession() as session:
        async with session.get(url + "api/state") as r:
            assert r.status == 200
        async with session.post(url + "api/stop") as r:
            assert r.status == 403
        async with session.post(url + "api/resume", headers=CONTROL) as r:
            assert r.status == 409  # not paused
        async with session.post(url + "api/prompts/p0%2F%2BX%2Fpose%231/confirm", headers=CONTROL) as r:
            assert r.status == 409  # no prompt awaited
        async with session.post(url + "api/stop", headers=CONTROL) as r:
            assert r.status == 200
        assert bench.requests == ["the web console"]
        for path in OUTSIDE:
            async with session.get(url.rstrip("/") + path) as r:
                assert r.status == 404, path
