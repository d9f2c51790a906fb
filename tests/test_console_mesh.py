"""The console on the site mesh (the shipped router with TLS, user/password and the role ACL, two cell
daemons; the fixture of tests/test_zenoh_mesh.py) with its own zenoh credentials per role: reads and
live updates on the viewer's, controls on the operator's, and the router's ACL still applies to it."""

from __future__ import annotations

import re
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("starlette")
from starlette.testclient import TestClient  # noqa: E402

from calsvc.console.app import Console, build_app  # noqa: E402
from calsvc.console.hub import Hub  # noqa: E402
from calsvc.console.mesh import Mesh as ConsoleMesh  # noqa: E402
from calsvc.console.results import Reports  # noqa: E402
from tests.console_support import USERS, write_users  # noqa: E402
from tests.test_zenoh_mesh import CELLS, Mesh, mesh  # noqa: E402, F401

pytestmark = pytest.mark.timeout(120)


def sign_in(client: TestClient, name: str) -> str:
    form = client.get("/login")
    token = re.search(r'name="csrf" value="([^"]+)"', form.text).group(1)  # type: ignore[union-attr]
    r = client.post("/login", content=f"csrf={token}&user={name}&password={USERS[name][1]}",
                    headers={"content-type": "application/x-www-form-urlencoded"})
    assert r.status_code == 303
    return re.search(r'name="csrf" content="([^"]+)"', client.get("/").text).group(1)  # type: ignore[union-attr]


def console_on(site: Mesh, roles: dict[str, str], tmp: Path) -> tuple[Console, Any]:
    hub = Hub()
    link = ConsoleMesh({role: site.client_config(user) for role, user in roles.items()}, hub, timeout=5.0)
    console = Console(users_file=write_users(tmp / "users.txt"), mesh=link, hub=hub, reports=Reports(tmp / "cache"))
    return console, link


def test_console_with_credentials_per_role(mesh: Mesh, tmp_path: Path) -> None:  # noqa: F811 (the fixture)
    console, link = console_on(mesh, {"operator": "operator", "viewer": "viewer"}, tmp_path)
    try:
        with TestClient(build_app(console), follow_redirects=False) as client:
            link.start_live()  # the viewer session's subscriptions: calsvc/*/state etc., as the ACL grants them
            csrf = sign_in(client, "olga")
            cells = client.get("/api/cells").json()["cells"]
            assert [c["cell"] for c in cells] == list(CELLS) and all(c["state"]["state"] for c in cells)
            deadline = time.monotonic() + 10
            while set(console.hub.states) != set(CELLS):
                assert time.monotonic() < deadline, f"live states of {sorted(console.hub.states)} only"
                time.sleep(0.05)
            start = {"plan": "random", "count": 30, "validation": 0, "identify": False}
            r = client.post("/api/cells/cell-a/campaigns", json=start, headers={"x-csrf-token": csrf})
            assert r.status_code == 200, r.text
            cid = r.json()["id"]
            stop = client.post("/api/estop", json={"cells": ["cell-a"]}, headers={"x-csrf-token": csrf})
            assert stop.status_code == 200 and "robot stopped" in stop.json()["cells"][0]["message"]
            abort = client.post(f"/api/cells/cell-a/campaigns/{cid}/abort", headers={"x-csrf-token": csrf})
            assert abort.status_code == 200 and abort.json()["status"] == "aborted"
    finally:
        link.close()


def test_the_routers_acl_applies_to_the_console(mesh: Mesh, tmp_path: Path) -> None:  # noqa: F811
    """A console given only the viewer's zenoh credentials cannot start a campaign, even for an operator."""
    console, link = console_on(mesh, {"viewer": "viewer"}, tmp_path)
    try:
        with TestClient(build_app(console), follow_redirects=False) as client:
            csrf = sign_in(client, "olga")
            assert client.get("/api/cells/cell-b/campaigns").status_code == 200  # reads are granted
            start = {"plan": "random", "count": 5, "validation": 0}
            r = client.post("/api/cells/cell-b/campaigns", json=start, headers={"x-csrf-token": csrf})
            assert r.status_code == 504 and "access control" in r.json()["error"], r.text
            assert all(c["status"] != "running" for c in client.get("/api/cells/cell-b/campaigns").json()["campaigns"])
    finally:
        link.close()


def test_a_slow_router_still_lists_every_cell(mesh: Mesh, tmp_path: Path) -> None:  # noqa: F811
    """The cells list (and the e-stop's "every cell alive") comes from a liveliness query that the
    router ends with its final reply; a router that answers late (a loaded machine: here it is stopped
    for 1.5 s) delays the list, it never empties it. A one-second limit on that query lost both cells."""
    _console, link = console_on(mesh, {"viewer": "viewer"}, tmp_path)
    router = mesh.procs["router"]
    try:
        assert set(link.cells_alive()) == set(CELLS)
        router.send_signal(signal.SIGSTOP)
        resume = threading.Timer(1.5, router.send_signal, (signal.SIGCONT,))
        resume.start()
        try:
            found = link.cells_alive()
        finally:
            resume.join()
            router.send_signal(signal.SIGCONT)
        assert set(found) == set(CELLS), f"cells alive after a late answer: {sorted(found)}"
    finally:
        link.close()


class _LostAnswers:
    """A read session whose liveliness queries the router ends at once with no token (seen on a loaded
    machine while every cell's token stood); it records the live subscriptions' callbacks."""

    def __init__(self) -> None:
        self.on_token: Any = None

    def declare_subscriber(self, key: str, handler: Any) -> Any:
        return _Declared()

    def liveliness(self) -> Any:
        session = self

        class Liveliness:
            def get(self, key: str, timeout: float) -> list[Any]:
                return []

            def declare_subscriber(self, key: str, handler: Any, history: bool) -> Any:
                assert history, "the subscriber must also get the tokens declared before it"
                session.on_token = handler
                return _Declared()

        return Liveliness()

    def close(self) -> None:
        pass


class _Declared:
    def undeclare(self) -> None:
        pass


class _Token:
    def __init__(self, key: str, kind: str) -> None:
        self.key_expr, self.kind = key, f"SampleKind.{kind}"


def test_an_empty_liveliness_answer_hides_no_cell_the_live_subscriber_knows() -> None:
    link = ConsoleMesh({}, Hub())
    lost = _LostAnswers()
    link.sessions["viewer"] = lost
    assert link.cells_alive() == {}  # not live yet: the query's answer is all there is
    link.start_live()
    for key in ("@calsvc/cell-a", "@calsvc/cell-a/robot", "@calsvc/cell-b", "@calsvc/cell-b/sim"):
        lost.on_token(_Token(key, "PUT"))
    assert link.cells_alive() == {"cell-a": {"robot"}, "cell-b": {"sim"}}
    lost.on_token(_Token("@calsvc/cell-a/robot", "DELETE"))  # a device link lost
    lost.on_token(_Token("@calsvc/cell-b", "DELETE"))  # a cell gone
    assert link.cells_alive() == {"cell-a": set()}
    link.close()
