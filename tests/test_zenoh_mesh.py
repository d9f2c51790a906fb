"""A site mesh on loopback: the shipped router configuration (deploy/zenoh/router.json5: TLS with
mutual authentication, user/password, role ACL) run by deploy/zenoh/zenoh_router.py, two cell daemons
(`calsvc serve --config`, sim drivers) connecting to it with deploy/zenoh/cell.json5, and clients of
every role. Certificates are made per run by deploy/zenoh/make-certs.sh; nothing secret is committed.

Slow (about 15 s: three processes to start and two campaigns), not skipped."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from calsvc.bus import keys
from calsvc.bus.messages import Ack, CampaignInfo, CampaignRef, CampaignStart, CellState, CompensateRequest
from calsvc.bus.rpc import RpcError, call
from calsvc.campaign.plans import RandomPlan

REPO = Path(__file__).resolve().parents[1]
ZENOH_DIR = REPO / "deploy" / "zenoh"
CELLS = ("cell-a", "cell-b")
PASSWORDS = {"cell-a": "pw-cell-a", "cell-b": "pw-cell-b", "operator": "pw-operator", "viewer": "pw-viewer"}

# Slow by test standards (processes and campaigns), so bounded as a whole rather than skipped.
pytestmark = [pytest.mark.timeout(120),
              pytest.mark.skipif(shutil.which("openssl") is None, reason="the openssl CLI makes the certificates")]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class NotifySocket:
    """A fake systemd notify socket (abstract name) to learn when a child process is ready."""

    def __init__(self) -> None:
        self.name = f"calsvc-mesh-{uuid.uuid4().hex}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name)

    @property
    def env(self) -> str:
        return "@" + self.name

    def wait_ready(self, proc: subprocess.Popen[bytes], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.sock.settimeout(0.2)
            try:
                if self.sock.recv(4096).startswith(b"READY=1"):
                    return
            except TimeoutError:
                if proc.poll() is not None:
                    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
                    raise AssertionError(f"process exited with {proc.returncode}: {err}") from None
        raise AssertionError("no READY=1 in time")


@dataclass
class Mesh:
    dir: Path
    port: int
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    @property
    def endpoint(self) -> str:
        return f"tls/localhost:{self.port}"

    def tls(self, name: str | None, ca: str = "ca.pem") -> dict[str, Any]:
        tls: dict[str, Any] = {"root_ca_certificate": str(self.dir / ca)}
        if name is not None:
            tls.update(enable_mtls=True, connect_certificate=str(self.dir / f"{name}.pem"),
                       connect_private_key=str(self.dir / f"{name}-key.pem"))
        return tls

    def client_config(self, user: str | None, password: str | None = None, cert: str | None = "",
                      endpoint: str | None = None, ca: str = "ca.pem") -> Any:
        """A client session's configuration; ``cert=""`` means the user's own certificate."""
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint or self.endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/link/tls", json.dumps(self.tls(user if cert == "" else cert, ca)))
        if user is not None:
            conf.insert_json5("transport/auth/usrpwd", json.dumps(
                {"user": user, "password": PASSWORDS.get(user, "x") if password is None else password}))
        return conf

    def open(self, user: str | None, **kw: Any) -> Any:
        return zenoh.open(self.client_config(user, **kw))


def make_certs(out: Path, *names: str) -> None:
    subprocess.run(["bash", str(ZENOH_DIR / "make-certs.sh"), str(out), *names], check=True,
                   capture_output=True, timeout=60)


def daemon_config(mesh: Mesh, cell: str) -> Path:
    path = mesh.dir / f"{cell}.toml"
    overrides = {
        "transport/link/tls/root_ca_certificate": str(mesh.dir / "ca.pem"),
        "transport/link/tls/connect_certificate": str(mesh.dir / f"{cell}.pem"),
        "transport/link/tls/connect_private_key": str(mesh.dir / f"{cell}-key.pem"),
        "transport/auth/usrpwd/user": cell,
        "transport/auth/usrpwd/password": PASSWORDS[cell],
    }
    table = ", ".join(f'"{k}" = {json.dumps(v)}' for k, v in overrides.items())
    path.write_text(f'''[service]
state_dir = "{mesh.dir / (cell + '-state')}"
status_interval = 0.2
[service.zenoh]
mode = "client"
listen = []
connect = ["{mesh.endpoint}"]
config_file = "{ZENOH_DIR / 'cell.json5'}"
overrides = {{ {table} }}
[cells.{cell}]
robot = {{ driver = "sim", world = "{cell}" }}
instruments = [{{ driver = "sim", world = "{cell}", instrument = "romer" }}]
model = {{ robot = "irb2000" }}
markers = {{ tcp = [0.0, 0.0, 0.05] }}
measure = {{ repeats = 2, settle_delay = 0.03 }}
[cells.{cell}.sim]
preset = "motta"
seed = {CELLS.index(cell) + 1}
''')
    return path


@pytest.fixture(scope="module")
def mesh(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Mesh]:
    d = tmp_path_factory.mktemp("mesh")
    make_certs(d, "router=localhost,IP:127.0.0.1", *CELLS, "operator", "viewer")
    make_certs(d / "rogue", "viewer")  # a certificate from another CA, for a known user name
    creds = d / "credentials.txt"
    creds.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    creds.chmod(0o600)
    m = Mesh(d, free_port())
    settings = {"listen/endpoints": [f"tls/127.0.0.1:{m.port}"],
                "transport/link/tls/root_ca_certificate": str(d / "ca.pem"),
                "transport/link/tls/listen_certificate": str(d / "router.pem"),
                "transport/link/tls/listen_private_key": str(d / "router-key.pem"),
                "transport/auth/usrpwd/dictionary_file": str(creds)}
    notify = NotifySocket()
    env = dict(os.environ, NOTIFY_SOCKET=notify.env, RUST_LOG="error")
    try:
        m.procs["router"] = subprocess.Popen(
            [sys.executable, str(ZENOH_DIR / "zenoh_router.py"), str(ZENOH_DIR / "router.json5"), "--log", "error",
             *[f"--set={k}={json.dumps(v)}" for k, v in settings.items()]],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        notify.wait_ready(m.procs["router"], 30)
        cell_notify = {cell: NotifySocket() for cell in CELLS}
        for cell in CELLS:
            m.procs[cell] = subprocess.Popen(
                [sys.executable, "-m", "calsvc.cli.main", "serve", "--config", str(daemon_config(m, cell)),
                 "--log-level", "WARNING"], cwd=REPO, env=dict(env, NOTIFY_SOCKET=cell_notify[cell].env),
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        for cell in CELLS:
            cell_notify[cell].wait_ready(m.procs[cell], 60)
        yield m
    finally:
        for name, proc in reversed(m.procs.items()):
            proc.terminate()
            try:
                code = proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = proc.wait()
            assert code == 0, f"{name} exited with {code}"


def no_reply(session: Any, key: str, payload: Any = None, timeout: float = 1.5) -> bool:
    body = payload.model_dump_json() if payload is not None else "{}"
    return list(session.get(key, payload=body, timeout=timeout)) == []


def status(session: Any, cell: str) -> CellState:
    return call(session, keys.key(cell, keys.STATUS), None, CellState, timeout=5)


def alive_cells(session: Any, tries: int = 10) -> set[str]:
    """Cells whose tokens the router lists. On a loaded machine the router now and then ends a liveliness
    query at once with no token while every token stands, so an empty answer is asked again, as
    ``calsvc status`` does (up to ``tries`` queries)."""
    found: set[str] = set()
    for _ in range(tries):
        found = {keys.cell_of_token(str(r.ok.key_expr))[0]
                 for r in session.liveliness().get("@calsvc/*", timeout=1.0) if r.ok is not None}
        if found:
            break
    return found


def test_viewer_sees_both_cells(mesh: Mesh) -> None:
    viewer = mesh.open("viewer")
    try:
        seen: dict[str, int] = {}
        lock = threading.Lock()

        def on_state(sample: Any) -> None:
            state = CellState.model_validate_json(sample.payload.to_bytes())
            with lock:
                seen[state.cell] = seen.get(state.cell, 0) + 1

        sub = viewer.declare_subscriber("calsvc/*/state", on_state)
        assert alive_cells(viewer) == set(CELLS)
        for cell in CELLS:
            assert status(viewer, cell).cell == cell
        deadline = time.monotonic() + 10
        while not all(seen.get(c, 0) >= 2 for c in CELLS):
            assert time.monotonic() < deadline, seen
            time.sleep(0.05)
        sub.undeclare()
        listing = viewer.get(keys.key("cell-a", keys.CAMPAIGN_LIST), payload="{}", timeout=5)
        assert [r.ok is not None for r in listing] == [True]
    finally:
        viewer.close()


def test_viewer_cannot_move_a_robot(mesh: Mesh) -> None:
    viewer = mesh.open("viewer")
    operator = mesh.open("operator")
    try:
        start = CampaignStart(calibration=[RandomPlan(count=5, seed=1)], validation=[])
        for cell in CELLS:
            assert no_reply(viewer, keys.key(cell, keys.CAMPAIGN_START), start)
            assert no_reply(viewer, keys.key(cell, keys.ESTOP))
            assert no_reply(viewer, keys.key(cell, keys.CAMPAIGN_ABORT), CampaignRef())
            assert no_reply(viewer, keys.key(cell, keys.COMPENSATE),
                            CompensateRequest(positions=[(1.0, 0.0, 1.0)]), timeout=0.5)
            assert no_reply(viewer, keys.key(cell, keys.IDENTIFY), CampaignRef(), timeout=0.5)
            # Wildcards do not widen the rights: a query on every key of the cell reaches nothing.
            assert no_reply(viewer, f"calsvc/{cell}/**", timeout=0.5)
            assert status(operator, cell).state == "idle"  # nothing was started
        # A viewer cannot impersonate a cell either: its queryable, its token and its publication go nowhere.
        fake = viewer.declare_queryable(keys.key("cell-a", keys.STATUS), lambda q: q.reply(q.key_expr, "{}"))
        token = viewer.liveliness().declare_token("@calsvc/cell-fake")
        got: list[str] = []
        sub = operator.declare_subscriber("calsvc/*/state", lambda s: got.append(s.payload.to_string()))
        time.sleep(0.3)
        viewer.put(keys.key("cell-a", keys.STATE), "forged")
        replies = list(operator.get(keys.key("cell-a", keys.STATUS), payload="{}", timeout=2))
        assert len(replies) == 1 and CellState.model_validate_json(replies[0].ok.payload.to_bytes()).cell == "cell-a"
        assert alive_cells(operator) == set(CELLS)
        time.sleep(0.5)
        assert got and "forged" not in got
        for obj in (sub, token, fake):
            obj.undeclare()
    finally:
        viewer.close()
        operator.close()


@pytest.mark.parametrize("who", ["no credentials", "wrong password", "unknown user", "no certificate",
                                 "certificate of another CA", "plain tcp"])
def test_unauthenticated_clients_get_nothing(mesh: Mesh, who: str) -> None:
    kw: dict[str, Any] = {
        "no credentials": {"user": None, "cert": "operator"},
        "wrong password": {"user": "operator", "password": "guess"},
        "unknown user": {"user": "mallory", "password": "pw-operator", "cert": "operator"},
        "no certificate": {"user": "operator", "cert": None},
        "certificate of another CA": {"user": "viewer", "cert": "rogue/viewer"},
        "plain tcp": {"user": "operator", "endpoint": f"tcp/127.0.0.1:{mesh.port}"},
    }[who]
    try:
        session = mesh.open(**kw)
    except zenoh.ZError:
        return  # refused at session open: the strongest "nothing"
    try:
        assert alive_cells(session, tries=1) == set()
        assert no_reply(session, keys.key("cell-a", keys.STATUS), timeout=1.0)
        assert no_reply(session, keys.key("cell-a", keys.CAMPAIGN_START), CampaignStart(), timeout=1.0)
    finally:
        session.close()


def test_a_password_counts_only_with_its_own_certificate(mesh: Mesh) -> None:
    """Usernames are tied to certificate names: a viewer's certificate with the operator's password
    (or the reverse) matches no subject, so it gets no rights at all, least of all to move a robot."""
    operator = mesh.open("operator")
    try:
        for user, cert in (("operator", "viewer"), ("viewer", "operator"), ("operator", "cell-a")):
            try:
                session = mesh.open(user, cert=cert)
            except zenoh.ZError:
                continue  # refused at open: nothing either
            try:
                assert no_reply(session, keys.key("cell-a", keys.CAMPAIGN_START), CampaignStart(), timeout=1.0)
                assert no_reply(session, keys.key("cell-a", keys.ESTOP), timeout=1.0)
                assert no_reply(session, keys.key("cell-a", keys.STATUS), timeout=1.0)
            finally:
                session.close()
        assert status(operator, "cell-a").state == "idle"  # nothing was started
    finally:
        operator.close()


def test_refusals_are_at_session_open(mesh: Mesh) -> None:
    """Authentication happens before any key is touched: every bad client fails to open at all."""
    for kw in ({"user": None, "cert": "operator"}, {"user": "operator", "password": "guess"},
               {"user": "operator", "cert": None}, {"user": "viewer", "cert": "rogue/viewer"}):
        with pytest.raises(zenoh.ZError):
            mesh.open(**kw).close()


def test_a_cell_serves_only_its_own_keys(mesh: Mesh) -> None:
    """cell-b's credentials cannot answer for cell-a, nor see cell-a's traffic."""
    rogue = mesh.open("cell-b", cert="cell-b")
    operator = mesh.open("operator")
    try:
        fake = rogue.declare_queryable(keys.key("cell-a", keys.CAMPAIGN_START),
                                       lambda q: q.reply(q.key_expr, '{"forged": true}'))
        token = rogue.liveliness().declare_token("@calsvc/cell-a/rogue")
        seen: list[str] = []
        sub = rogue.declare_subscriber("calsvc/cell-a/**", lambda s: seen.append(str(s.key_expr)))
        time.sleep(0.5)
        tokens = {str(r.ok.key_expr) for r in operator.liveliness().get("@calsvc/**", timeout=1.0) if r.ok}
        assert "@calsvc/cell-a/rogue" not in tokens and "@calsvc/cell-a" in tokens
        assert no_reply(rogue, keys.key("cell-a", keys.STATUS), timeout=0.5)  # a cell is no client
        assert seen == []  # cell-a publishes its state every 0.2 s; none of it reached cell-b
        for obj in (sub, token, fake):
            obj.undeclare()
    finally:
        rogue.close()
        operator.close()


def test_operator_runs_two_campaigns_concurrently(mesh: Mesh) -> None:
    operator = mesh.open("operator")
    viewer = mesh.open("viewer")
    try:
        progress: dict[str, int] = {c: 0 for c in CELLS}
        sub = viewer.declare_subscriber("calsvc/*/campaign/progress",
                                        lambda s: progress.__setitem__(str(s.key_expr).split("/")[1],
                                                                       progress[str(s.key_expr).split("/")[1]] + 1))
        time.sleep(0.3)
        infos = {}
        for i, cell in enumerate(CELLS):
            start = CampaignStart(calibration=[RandomPlan(count=40, seed=10 + i)],
                                  validation=[RandomPlan(count=10, seed=20 + i)], seed=i)
            infos[cell] = call(operator, keys.key(cell, keys.CAMPAIGN_START), start, CampaignInfo, timeout=30)
            assert infos[cell].status == "running" and infos[cell].total == 50
        both_running = False
        deadline = time.monotonic() + 60
        final: dict[str, CampaignInfo] = {}
        while len(final) < len(CELLS):
            assert time.monotonic() < deadline, final
            now = {c: call(operator, keys.key(c, keys.CAMPAIGN_STATUS), CampaignRef(campaign=infos[c].id),
                           CampaignInfo, timeout=5) for c in CELLS if c not in final}
            if len(now) == len(CELLS) and all(i.status == "running" and 0 < i.measured < i.total
                                              for i in now.values()):
                both_running = True
            final.update({c: i for c, i in now.items() if i.status in ("done", "failed", "aborted")})
            time.sleep(0.05)
        assert both_running, "the two campaigns never ran at the same time"
        for cell in CELLS:
            info = final[cell]
            assert info.status == "done" and info.measured + info.skipped == 50, info.reason
            assert info.statistics is not None
            val = info.statistics["validation"]
            assert val["after"].mean < val["before"].mean / 3
            assert progress[cell] >= 40  # the viewer watched both campaigns pose by pose
        assert final["cell-a"].id != final["cell-b"].id
        # An emergency stop from an operator is always accepted.
        for cell in CELLS:
            ack = call(operator, keys.key(cell, keys.ESTOP), None, Ack, timeout=5)
            assert ack.ok
        sub.undeclare()
    finally:
        operator.close()
        viewer.close()


def test_operator_pauses_stops_and_aborts(mesh: Mesh) -> None:
    operator = mesh.open("operator")
    try:
        start = CampaignStart(calibration=[RandomPlan(count=200, seed=5)], validation=[], identify=False)
        info = call(operator, keys.key("cell-b", keys.CAMPAIGN_START), start, CampaignInfo, timeout=30)
        ref = CampaignRef(campaign=info.id)
        paused = call(operator, keys.key("cell-b", keys.CAMPAIGN_PAUSE), ref, CampaignInfo, timeout=10)
        deadline = time.monotonic() + 10
        while paused.status != "paused":
            assert time.monotonic() < deadline, paused
            time.sleep(0.05)
            paused = call(operator, keys.key("cell-b", keys.CAMPAIGN_STATUS), ref, CampaignInfo)
        resumed = call(operator, keys.key("cell-b", keys.CAMPAIGN_RESUME), ref, CampaignInfo, timeout=10)
        assert resumed.status == "running"
        # An emergency stop in the middle of a campaign is accepted at once and pauses it.
        t0 = time.monotonic()
        ack = call(operator, keys.key("cell-b", keys.ESTOP), None, Ack, timeout=5)
        assert ack.ok and "robot stopped" in ack.message and time.monotonic() - t0 < 3.0
        halted = call(operator, keys.key("cell-b", keys.CAMPAIGN_STATUS), ref, CampaignInfo)
        assert halted.status == "paused" and halted.measured < 200, halted
        resumed = call(operator, keys.key("cell-b", keys.CAMPAIGN_RESUME), ref, CampaignInfo, timeout=10)
        assert resumed.status == "running"
        aborted = call(operator, keys.key("cell-b", keys.CAMPAIGN_ABORT), ref, CampaignInfo, timeout=40)
        assert aborted.status == "aborted" and aborted.measured < 200
        with pytest.raises(RpcError) as err:  # the daemon's own checks: nothing to resume any more
            call(operator, keys.key("cell-b", keys.CAMPAIGN_RESUME), ref, CampaignInfo, timeout=5)
        assert err.value.code in ("conflict", "not_found", "invalid")
    finally:
        operator.close()
