"""The console's server without a browser (Starlette TestClient) and without zenoh (a recording mesh):
sign-in, cookies, CSRF, roles, the start form's validation, refusal without a users file, slow clients."""

from __future__ import annotations

import asyncio
import io
import json
import os
import re
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("starlette")
from starlette.testclient import TestClient  # noqa: E402

from calsvc.bus import keys  # noqa: E402
from calsvc.bus.messages import Ack, CampaignInfo, CampaignList, CampaignResults, CellState, DeviceState  # noqa: E402
from calsvc.cli.main import main  # noqa: E402
from calsvc.console.app import Console, build_app  # noqa: E402
from calsvc.console.hub import QUEUE, Event, Hub  # noqa: E402
from calsvc.console.results import Reports  # noqa: E402
from calsvc.console.users import UsersFileError, load_users, verify_password  # noqa: E402
from tests.console_support import USERS, write_users  # noqa: E402


def _info(status: str = "running", result_dir: str | None = None) -> CampaignInfo:
    return CampaignInfo(id="motta-1", cell="motta", status=status, created=1.0, updated=2.0, total=10, measured=3,
                        skipped=1, pending=6, result_dir=result_dir)  # type: ignore[arg-type]


class RecordingMesh:
    """Answers like a daemon with one cell and records every request the console sends."""

    def __init__(self, result_dir: str | None = None) -> None:
        self.calls: list[tuple[str, str, str, Any]] = []
        self.result_dir = result_dir

    async def call(self, purpose: str, cell: str, suffix: str, request: Any, reply: Any, timeout: float | None = None
                   ) -> Any:
        self.calls.append((purpose, cell, suffix, request))
        if suffix == keys.STATUS:
            return CellState(cell=cell, state="idle", devices=[DeviceState(name="robot", kind="robot", driver="sim",
                                                                            state="connected")], time=0.0)
        if suffix == keys.CAMPAIGN_LIST:
            return CampaignList(campaigns=[_info("done")])
        if suffix == keys.CAMPAIGN_RESULTS:
            return CampaignResults(campaign=_info("done", self.result_dir), poses=[])
        if suffix == keys.ESTOP:
            return Ack(message="robot stopped")
        return _info("done" if suffix == keys.CAMPAIGN_STATUS else "running", self.result_dir)

    async def alive_cells(self) -> dict[str, set[str]]:
        return {"motta": {"robot"}}

    def start_live(self) -> None:
        pass

    def close(self) -> None:
        pass

    def controls(self) -> list[str]:
        return [s for _, _, s, _ in self.calls if s not in (keys.STATUS, keys.CAMPAIGN_LIST, keys.CAMPAIGN_STATUS,
                                                             keys.CAMPAIGN_RESULTS)]


@pytest.fixture(scope="module")
def users_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_users(tmp_path_factory.mktemp("users") / "users.txt")


@pytest.fixture()
def console(users_file: Path, tmp_path: Path) -> tuple[TestClient, RecordingMesh]:
    mesh = RecordingMesh()
    app = build_app(Console(users_file=users_file, mesh=mesh, hub=Hub(), reports=Reports(tmp_path / "cache")))
    return TestClient(app, follow_redirects=False), mesh


def sign_in(client: TestClient, name: str, password: str | None = None) -> str:
    """Sign in through the form; returns the session's CSRF token from the page."""
    form = client.get("/login")
    token = re.search(r'name="csrf" value="([^"]+)"', form.text).group(1)  # type: ignore[union-attr]
    r = client.post("/login", content=f"csrf={token}&user={name}&password={password or USERS[name][1]}&next=/",
                    headers={"content-type": "application/x-www-form-urlencoded"})
    assert r.status_code == 303, r.text
    page = client.get("/")
    return re.search(r'name="csrf" content="([^"]+)"', page.text).group(1)  # type: ignore[union-attr]


def test_without_a_users_file_the_console_refuses_to_start(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["console"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "calsvc console adduser --users" in err and "--role operator" in err
    assert main(["console", "--users", str(tmp_path / "none.txt")]) == 2
    assert capsys.readouterr().err.strip() == f"calsvc console: error: {tmp_path / 'none.txt'}: no such users file"
    bad = tmp_path / "bad.txt"
    bad.write_text("# users\nolga operator $argon2id$x\nvictor admin $argon2id$y\n")
    assert main(["console", "--users", str(bad)]) == 2
    assert capsys.readouterr().err.strip() == (f"calsvc console: error: {bad}:3: role 'admin': must be operator or "
                                               "viewer")
    bad.write_text("olga operator plaintext\n")
    with pytest.raises(UsersFileError, match=r"bad.txt:1: the password field is not an argon2 hash"):
        load_users(bad)


def test_adduser_hashes_the_password_from_stdin(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "u.txt"
    monkeypatch.setattr("sys.stdin", io.StringIO("a long password\n"))
    assert main(["console", "adduser", "--users", str(path), "ann", "--role", "viewer"]) == 0
    assert capsys.readouterr().out.strip() == f"added ann (viewer) in {path}"
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert "a long password" not in path.read_text()
    users = load_users(path)
    assert users["ann"].role == "viewer" and users["ann"].hash.startswith("$argon2id$")
    assert verify_password(users["ann"], "a long password") and not verify_password(users["ann"], "a long passwor")
    assert not verify_password(None, "a long password")
    monkeypatch.setattr("sys.stdin", io.StringIO("another password\n"))
    assert main(["console", "adduser", "--users", str(path), "ann", "--role", "operator"]) == 0
    assert capsys.readouterr().out.startswith("updated ann (operator)")
    users = load_users(path)
    assert list(users) == ["ann"] and users["ann"].role == "operator"
    assert verify_password(users["ann"], "another password")
    monkeypatch.setattr("sys.stdin", io.StringIO("short\n"))
    assert main(["console", "adduser", "--users", str(path), "bo", "--role", "viewer"]) == 2
    assert "at least 8 characters" in capsys.readouterr().err


def test_everything_needs_a_session(console: tuple[TestClient, RecordingMesh]) -> None:
    client, mesh = console
    r = client.get("/cells/motta")
    assert r.status_code == 303 and r.headers["location"] == "/login?next=/cells/motta"
    for url in ("/api/cells", "/api/events", "/api/cells/motta/campaigns", "/cells/motta/campaigns/motta-1/report.html",
                "/cells/motta/campaigns/motta-1/files/cell.urdf"):
        assert client.get(url).status_code == 401, url
    for url in ("/api/estop", "/api/cells/motta/campaigns", "/api/cells/motta/campaigns/motta-1/pause"):
        assert client.post(url, json={}).status_code == 401, url
    assert mesh.calls == []
    assert client.get("/static/console.js").status_code == 200  # the sign-in page's own assets


def test_sign_in_sets_a_strict_http_only_session_cookie(console: tuple[TestClient, RecordingMesh]) -> None:
    client, _ = console
    form = client.get("/login")
    token = re.search(r'name="csrf" value="([^"]+)"', form.text).group(1)  # type: ignore[union-attr]
    post = {"content-type": "application/x-www-form-urlencoded"}
    wrong = client.post("/login", content=f"csrf={token}&user=olga&password=nope", headers=post)
    assert wrong.status_code == 401 and "wrong user name or password" in wrong.text
    assert "calsvc_session" not in wrong.headers.get("set-cookie", "")
    token = re.search(r'name="csrf" value="([^"]+)"', wrong.text).group(1)  # type: ignore[union-attr]
    unknown = client.post("/login", content=f"csrf={token}&user=mallory&password=nope", headers=post)
    assert unknown.status_code == 401 and "wrong user name or password" in unknown.text
    forged = client.post("/login", content=f"csrf=forged&user=olga&password={USERS['olga'][1]}", headers=post)
    assert forged.status_code == 403  # login CSRF: the form's token must match its cookie
    fresh = re.search(r'name="csrf" value="([^"]+)"', forged.text).group(1)  # type: ignore[union-attr]
    ok = client.post("/login", content=f"csrf={fresh}&user=olga&password={USERS['olga'][1]}&next=//evil.example/",
                     headers=post)
    assert ok.status_code == 303 and ok.headers["location"] == "/"  # no open redirect
    cookie = next(c for c in ok.headers.get_list("set-cookie") if c.startswith("calsvc_session="))
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "Path=/" in cookie
    assert "olga" not in cookie
    page = client.get("/")
    assert page.status_code == 200 and "olga" in page.text
    assert "script-src 'self'" in page.headers["content-security-policy"]


def test_csrf_token_and_origin_guard_every_state_change(console: tuple[TestClient, RecordingMesh]) -> None:
    client, mesh = console
    csrf = sign_in(client, "olga")
    start = {"plan": "random", "count": 7, "validation": 2, "seed": 3}
    assert client.post("/api/cells/motta/campaigns", json=start).status_code == 403
    assert client.post("/api/cells/motta/campaigns", json=start, headers={"x-csrf-token": "x" * 43}).status_code == 403
    evil = {"x-csrf-token": csrf, "origin": "http://evil.example"}
    assert client.post("/api/cells/motta/campaigns", json=start, headers=evil).status_code == 403
    assert client.post("/api/estop", json={}, headers={"x-csrf-token": "nope"}).status_code == 403
    assert client.post("/logout", content="csrf=nope", headers={
        "content-type": "application/x-www-form-urlencoded"}).status_code == 403
    assert mesh.controls() == []
    same = {"x-csrf-token": csrf, "origin": "http://testserver"}
    r = client.post("/api/cells/motta/campaigns", json=start, headers=same)
    assert r.status_code == 200 and r.json()["id"] == "motta-1"
    purpose, cell, suffix, request = mesh.calls[-1]
    assert (purpose, cell, suffix) == ("control", "motta", keys.CAMPAIGN_START)
    assert request.calibration[0].count == 7 and request.calibration[0].seed == 3
    assert request.validation[0].count == 2 and request.identify


def test_viewers_get_no_controls_and_403_for_control_requests(console: tuple[TestClient, RecordingMesh]) -> None:
    client, mesh = console
    csrf = sign_in(client, "victor")
    page = client.get("/cells/motta").text
    assert 'id="estop"' in page and "start-form" not in page
    live = client.get("/cells/motta/campaigns/motta-1").text
    assert not re.search(r'id="(pause|resume|abort|controls)"', live)
    headers = {"x-csrf-token": csrf}
    for url in ("/api/cells/motta/campaigns", "/api/cells/motta/campaigns/motta-1/pause",
                "/api/cells/motta/campaigns/motta-1/resume", "/api/cells/motta/campaigns/motta-1/abort"):
        r = client.post(url, json={"plan": "motta"}, headers=headers)
        assert r.status_code == 403 and "viewers may not control" in r.json()["error"], url
    assert mesh.controls() == []
    r = client.post("/api/estop", json={"cells": ["motta"]}, headers=headers)  # the e-stop is everyone's
    assert r.status_code == 200 and r.json()["cells"] == [{"cell": "motta", "ok": True, "message": "robot stopped"}]
    assert mesh.calls[-1][:3] == ("estop", "motta", keys.ESTOP)
    assert client.get("/api/cells").json()["cells"][0]["state"]["state"] == "idle"


def test_operator_controls_reach_the_daemon(console: tuple[TestClient, RecordingMesh]) -> None:
    client, mesh = console
    csrf = sign_in(client, "olga")
    page = client.get("/cells/motta/campaigns/motta-1").text
    assert all(f'id="{b}"' in page for b in ("pause", "resume", "abort", "estop"))
    for verb, suffix in (("pause", keys.CAMPAIGN_PAUSE), ("resume", keys.CAMPAIGN_RESUME),
                         ("abort", keys.CAMPAIGN_ABORT)):
        r = client.post(f"/api/cells/motta/campaigns/motta-1/{verb}", headers={"x-csrf-token": csrf})
        assert r.status_code == 200
        assert mesh.calls[-1][:3] == ("control", "motta", suffix) and mesh.calls[-1][3].campaign == "motta-1"
    assert "olga" in mesh.calls[-1][3].reason
    assert client.post("/api/cells/motta/campaigns/motta-1/explode", headers={"x-csrf-token": csrf}).status_code == 404
    r = client.post("/api/estop", json={}, headers={"x-csrf-token": csrf})  # no cells named: every cell alive
    assert r.status_code == 200 and [c["cell"] for c in r.json()["cells"]] == ["motta"]


def test_the_start_form_is_validated_like_the_cli(console: tuple[TestClient, RecordingMesh]) -> None:
    from calsvc.cli.main import build_parser
    from calsvc.cli.service import start_request

    client, mesh = console
    headers = {"x-csrf-token": sign_in(client, "olga")}

    def start(body: dict[str, Any]) -> Any:
        return client.post("/api/cells/motta/campaigns", json=body, headers=headers)

    cases = [({"plan": "spiral"}, "plan: must be motta, random or file"),
             ({"plan": "random", "count": "many"}, "count: must be an integer"),
             ({"plan": "random", "validation": -1}, "--validation -1: 0 (none) to 100000 poses"),
             ({"plan": "random", "count": 0}, "--count 0: the random plan needs 1 to 100000 poses"),
             ({"plan": "motta", "verify": 5, "identify": False}, "run after identification: drop --no-identify"),
             ({"plan": "motta", "targets_name": "t.csv", "targets_csv": "x,y,z\n1,2\n"}, "t.csv"),
             ({"plan": "file"}, "choose a pose file"),
             ({"plan": "file", "poses_name": "cell7.csv", "poses_csv": "q1,q2\n0.1,0.2\n0.1,x\n"},
              "cell7.csv:3: joint values q1..qN must be numbers"),
             ({"plan": "file", "poses_name": "v.csv", "poses_csv": "q1,q2,set\n0.1,0.2,validation\n"},
              "v.csv: no calibration poses"),
             ({"plan": "motta", "name": "x" * 201}, "name: text of at most 200")]
    for body, message in cases:
        r = start(body)
        assert r.status_code == 400 and message in r.json()["error"], (body, r.json())
    assert mesh.controls() == []
    r = start({"plan": "file", "poses_name": "p.csv", "identify": False,
               "poses_csv": "q1,q2,q3,q4,q5,q6,set\n0,0.1,0.2,0,0.5,0,calibration\n0,0.2,0.2,0,0.5,0,validation\n"})
    assert r.status_code == 200
    sent = mesh.calls[-1][3]
    assert sent.calibration[0].poses == [[0, 0.1, 0.2, 0, 0.5, 0]] and sent.validation[0].poses == [[0, 0.2, 0.2, 0, 0.5, 0]]
    assert not sent.identify
    start({"plan": "motta", "seed": "5", "validation": "12", "verify": "7", "iso9283": "3", "name": " line 3 "})
    argv = ["campaign", "start", "--seed", "5", "--validation", "12", "--verify", "7", "--iso9283", "3"]
    cli = start_request(build_parser(argv).parse_args(argv))
    assert mesh.calls[-1][3] == cli.model_copy(update={"name": "line 3"})
    assert [p.kind for p in cli.verification] == ["random", "iso9283"]


def test_sign_out_and_removed_users_end_the_session(console: tuple[TestClient, RecordingMesh], users_file: Path,
                                                    tmp_path: Path) -> None:
    client, _ = console
    csrf = sign_in(client, "olga")
    r = client.post("/logout", content=f"csrf={csrf}", headers={"content-type": "application/x-www-form-urlencoded"})
    assert r.status_code == 303 and client.get("/api/cells").status_code == 401
    # A user removed from the file (or given another role) is signed out at the next sign-in check.
    own = tmp_path / "users.txt"
    own.write_text(users_file.read_text())
    app = build_app(Console(users_file=own, mesh=RecordingMesh(), hub=Hub(), reports=Reports(tmp_path / "c")))
    a, b = TestClient(app, follow_redirects=False), TestClient(app, follow_redirects=False)
    sign_in(a, "olga")
    own.write_text("\n".join(line for line in own.read_text().splitlines() if not line.startswith("olga")) + "\n")
    os.utime(own, (1, 1))
    sign_in(b, "victor")  # the reload happens on a sign-in
    assert a.get("/api/cells").status_code == 401 and b.get("/api/cells").status_code == 200


def test_results_files_only_from_the_result_directory(users_file: Path, tmp_path: Path) -> None:
    result = tmp_path / "results" / "motta" / "motta-1"
    result.mkdir(parents=True)
    (result / "report.json").write_text(json.dumps({"statistics": {}}))
    (result / "cell.urdf").write_text("<robot name='cell'/>")
    (tmp_path / "results" / "secret.txt").write_text("no")
    mesh = RecordingMesh(str(result))
    client = TestClient(build_app(Console(users_file=users_file, mesh=mesh, hub=Hub(),
                                          reports=Reports(tmp_path / "cache"))), follow_redirects=False)
    sign_in(client, "victor")
    r = client.get("/cells/motta/campaigns/motta-1/files/cell.urdf")
    assert r.status_code == 200 and r.text == "<robot name='cell'/>"
    assert 'filename="motta-1-cell.urdf"' in r.headers["content-disposition"]
    assert client.get("/cells/motta/campaigns/motta-1/files/robot.urdf").status_code == 404  # not written
    assert client.get("/cells/motta/campaigns/motta-1/files/..%2F..%2Fsecret.txt").status_code == 404
    page = client.get("/cells/motta/campaigns/motta-1/results").text
    assert 'href="/cells/motta/campaigns/motta-1/files/cell.urdf"' in page and "robot.urdf: not available" in page
    mesh.result_dir = "/nowhere/motta-1"
    page = client.get("/cells/motta/campaigns/motta-1/results").text
    assert "not reachable from the console" in page and "<iframe" not in page


def test_a_slow_client_is_dropped_and_the_publisher_never_waits() -> None:
    async def scenario() -> tuple[int, int, bool, int]:
        hub = Hub()
        hub.bind(asyncio.get_running_loop())
        slow, fast = hub.subscribe(None), hub.subscribe("motta")
        other = hub.subscribe("cell-b")
        received = 0
        for i in range(QUEUE + 50):
            hub.publish(Event("motta", "progress", json.dumps({"campaign": "c1", "done": i})))
            while not fast.queue.empty():  # a client that keeps up
                fast.queue.get_nowait()
                received += 1
        return received, slow.queue.qsize(), slow.dropped, other.queue.qsize()

    received, slow_left, dropped, other = asyncio.run(scenario())
    assert received == QUEUE + 50 and dropped and slow_left == 1 and other == 0  # only the end-of-stream marker left


def test_the_event_stream_carries_the_cells_publications(users_file: Path, tmp_path: Path) -> None:
    hub = Hub()
    app = build_app(Console(users_file=users_file, mesh=RecordingMesh(), hub=hub, reports=Reports(tmp_path)))
    with TestClient(app, follow_redirects=False) as client:  # the lifespan binds the hub to the app's loop
        sign_in(client, "victor")
        with client.stream("GET", "/api/events?cell=motta") as stream:
            assert stream.headers["content-type"].startswith("text/event-stream")
            lines = stream.iter_lines()
            assert next(lines) == "retry: 2000" and next(lines) == "event: hello"
            hub.publish_threadsafe(Event("cell-b", "progress", json.dumps({"campaign": "b-1", "done": 1})))
            hub.publish_threadsafe(Event("motta", "progress", json.dumps({"campaign": "m-1", "done": 2})))
            got = []
            for line in lines:  # up to motta's event (a keepalive comes only after 15 quiet seconds)
                got.append(line)
                if line.startswith('data: {"campaign": "m-1"'):
                    break
            events = [line for line in got if line.startswith(("event:", "data:"))]
            assert events == ["data: {}", "event: progress", 'data: {"campaign": "m-1", "done": 2}']  # not cell-b's
    assert hub.history["m-1"][0]["done"] == 2 and hub.subscribers == set()


def test_tls_serves_https_with_secure_cookies(users_file: Path, tmp_path: Path) -> None:
    import http.client
    import shutil
    import ssl
    import subprocess
    import urllib.request

    from calsvc.console.server import Server, bind

    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (to make a test certificate)")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=127.0.0.1",
                    "-addext", "subjectAltName=IP:127.0.0.1", "-keyout", str(key), "-out", str(cert)],
                   check=True, capture_output=True)
    console = Console(users_file=users_file, mesh=RecordingMesh(), hub=Hub(), reports=Reports(tmp_path), secure=True)
    server = Server(console, bind("127.0.0.1:0"), cert, key).start()
    try:
        assert server.url.startswith("https://127.0.0.1:")
        context = ssl.create_default_context(cafile=str(cert))
        with urllib.request.urlopen(server.url + "/login", context=context, timeout=10) as r:
            assert r.status == 200 and "Secure" in r.headers["set-cookie"] and "HttpOnly" in r.headers["set-cookie"]
        with pytest.raises((OSError, http.client.HTTPException)):  # no plain HTTP on the TLS port
            urllib.request.urlopen(server.url.replace("https", "http") + "/login", timeout=10)
    finally:
        server.stop()


def test_repeated_failed_sign_ins_lock_the_name(console: tuple[TestClient, RecordingMesh],
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    import calsvc.console.app as app_module

    monkeypatch.setattr(app_module, "LOCK_FAILURES", 2)
    client, _ = console
    post = {"content-type": "application/x-www-form-urlencoded"}

    def attempt(password: str) -> int:
        token = re.search(r'name="csrf" value="([^"]+)"', client.get("/login").text).group(1)  # type: ignore[union-attr]
        return client.post("/login", content=f"csrf={token}&user=olga&password={password}", headers=post).status_code

    assert [attempt("wrong-1"), attempt("wrong-2")] == [401, 401]
    assert attempt(USERS["olga"][1]) == 429  # locked: even the right password waits out the window
    assert client.get("/api/cells").status_code == 401
    sign_in(client, "victor")  # other names are not locked
    monkeypatch.setattr(app_module, "LOCK_WINDOW", 0.0)
    assert attempt(USERS["olga"][1]) == 303


def test_a_long_campaigns_history_is_thinned_not_cut() -> None:
    from calsvc.console.hub import HISTORY

    hub = Hub()
    for i in range(3 * HISTORY):
        hub.publish(Event("motta", "progress", json.dumps({"campaign": "long", "done": i + 1, "total": 3 * HISTORY})))
    done = [p["done"] for p in hub.history["long"]]
    assert len(done) <= HISTORY and done[0] == 1 and done[-1] == 3 * HISTORY and done == sorted(done)
    gaps = [b - a for a, b in zip(done, done[1:], strict=False)]
    assert max(gaps) <= 3 * HISTORY / 500  # the whole curve: no gap wider than a pixel or two of the chart
