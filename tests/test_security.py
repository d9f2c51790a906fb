"""Security properties that need no running mesh: the shipped ACL grants exactly the roles' rights for
every key the daemon serves (a new queryable must be classified here before it ships), names cannot
widen key expressions, certificates are made right, no private key is committed, and the daemon
rejects malformed requests on every queryable whatever the network let through."""

from __future__ import annotations

import json
import re
import shutil
import socket
import stat
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from calsvc.bus import keys
from calsvc.bus.rpc import RpcError, call_raw

REPO = Path(__file__).resolve().parents[1]
ROUTER = REPO / "deploy" / "zenoh" / "router.json5"

READ = {keys.STATUS, keys.CAMPAIGN_STATUS, keys.CAMPAIGN_LIST, keys.CAMPAIGN_RESULTS, keys.MODEL}
CONTROL = {keys.CAMPAIGN_START, keys.CAMPAIGN_PAUSE, keys.CAMPAIGN_RESUME, keys.CAMPAIGN_ABORT, keys.IDENTIFY,
           keys.COMPENSATE, keys.ESTOP}
CELL = "cell-a"
OTHER = "cell-b"
# Built from pieces, so that this file does not trip its own check.
PEM_KEY = "-----BEGIN " + "PRIVATE " + "KEY-----"
ANY_PEM_KEY = re.compile("-----BEGIN [A-Z ]*" + "PRIVATE " + "KEY-----")


def queryables() -> set[str]:
    """Every key suffix keys.py defines that is not a publication: the daemon's queryables."""
    names = {v for k, v in vars(keys).items() if k.isupper() and isinstance(v, str) and k not in ("ROOT",)}
    return names - set(keys.PUBLICATIONS)


class Acl:
    def __init__(self, path: Path) -> None:
        self.raw: dict[str, Any] = json.loads(zenoh.Config.from_file(str(path)).get_json("access_control"))
        self.rules = {r["id"]: r for r in self.raw["rules"]}
        self.subjects = {s["id"]: s for s in self.raw["subjects"]}

    def rules_of(self, user: str) -> list[dict[str, Any]]:
        subjects = {sid for sid, s in self.subjects.items() if user in s.get("usernames", [])}
        return [self.rules[rid] for p in self.raw["policies"] if subjects & set(p["subjects"]) for rid in p["rules"]]

    def allows(self, user: str, message: str, flow: str, key: str) -> bool:
        for rule in self.rules_of(user):
            if (rule["permission"] == "allow" and message in rule["messages"]
                    and flow in rule.get("flows", ["ingress", "egress"])
                    and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in rule["key_exprs"])):
                return True
        return False

    def can_ask(self, user: str, key: str) -> bool:
        """A query from ``user`` reaches the queryable and its reply comes back."""
        return self.allows(user, "query", "ingress", key) and self.allows(user, "reply", "egress", key)


@pytest.fixture(scope="module")
def acl() -> Acl:
    return Acl(ROUTER)


def test_every_queryable_is_classified() -> None:
    assert queryables() == READ | CONTROL, "classify the new queryable as READ or CONTROL and extend router.json5"


def test_default_deny_and_well_formed(acl: Acl) -> None:
    assert acl.raw["enabled"] is True and acl.raw["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl.rules.values())  # allow-list only: no overlaps to reason about
    used = {rid for p in acl.raw["policies"] for rid in p["rules"]}
    assert used == set(acl.rules), "every rule is used, every used rule exists"
    assert {sid for p in acl.raw["policies"] for sid in p["subjects"]} == set(acl.subjects)
    users = [u for s in acl.subjects.values() for u in s["usernames"]]
    assert len(users) == len(set(users)), "a user name belongs to one subject"
    assert all(s.get("usernames") for s in acl.subjects.values()), "no wildcard subject"


@pytest.mark.parametrize("suffix", sorted(READ | CONTROL))
def test_roles_on_every_queryable(acl: Acl, suffix: str) -> None:
    for cell in (CELL, OTHER):
        key = keys.key(cell, suffix)
        assert acl.can_ask("operator", key)
        assert acl.can_ask("viewer", key) == (suffix in READ)
        assert not acl.can_ask(CELL, key) and not acl.can_ask("nobody", key)
        # Only the cell itself answers: it receives the query and may reply under its own keys.
        assert acl.allows(cell, "query", "egress", key) and acl.allows(cell, "reply", "ingress", key)
        assert acl.allows(cell, "declare_queryable", "ingress", key)
        assert not acl.allows(OTHER if cell == CELL else CELL, "declare_queryable", "ingress", key)
        for user in ("operator", "viewer"):
            assert not acl.allows(user, "declare_queryable", "ingress", key)
            assert not acl.allows(user, "reply", "ingress", key)


@pytest.mark.parametrize("suffix", keys.PUBLICATIONS)
def test_roles_on_every_publication(acl: Acl, suffix: str) -> None:
    key = keys.key(CELL, suffix)
    for user in ("operator", "viewer"):
        pattern = f"{keys.ROOT}/*/{suffix}"
        assert acl.allows(user, "declare_subscriber", "ingress", pattern)
        assert acl.allows(user, "put", "egress", key)
        assert not acl.allows(user, "put", "ingress", key)  # nobody but the cell publishes its state
    assert acl.allows(CELL, "put", "ingress", key) and not acl.allows(OTHER, "put", "ingress", key)
    assert acl.allows(CELL, "declare_subscriber", "egress", f"{keys.ROOT}/*/{suffix}")
    assert not acl.allows("nobody", "declare_subscriber", "ingress", f"{keys.ROOT}/*/{suffix}")


def test_liveliness(acl: Acl) -> None:
    token = keys.token(CELL)
    device = keys.token(CELL, "robot")
    for user in ("operator", "viewer"):
        assert acl.allows(user, "liveliness_query", "ingress", "@calsvc/*")
        assert acl.allows(user, "liveliness_token", "egress", token)
        assert not acl.allows(user, "liveliness_token", "ingress", token)
    assert acl.allows(CELL, "liveliness_token", "ingress", token)
    assert acl.allows(CELL, "liveliness_token", "ingress", device)
    assert not acl.allows(OTHER, "liveliness_token", "ingress", token)
    assert not acl.allows(CELL, "liveliness_token", "ingress", keys.token(OTHER))


def test_wide_subscriptions_and_queries_are_not_granted(acl: Acl) -> None:
    """ACL matches a message's key expression against the rule's: a wider request matches nothing."""
    for user in ("operator", "viewer"):
        for wide in ("**", "calsvc/**", f"calsvc/{CELL}/**", "calsvc/*/*", "@/**"):
            assert not acl.allows(user, "declare_subscriber", "ingress", wide)
            assert not acl.allows(user, "query", "ingress", wide)


@pytest.mark.parametrize("bad", ["*", "**", "a/b", "$*", "cell*", "@cell", "", "a b", "../x", "cell?"])
def test_cell_names_cannot_widen_key_expressions(bad: str) -> None:
    with pytest.raises(ValueError):
        keys.check_name(bad)


def test_router_transport_is_tls_mtls_and_usrpwd() -> None:
    conf = zenoh.Config.from_file(str(ROUTER))

    def get(path: str) -> Any:
        return json.loads(conf.get_json(path))

    assert get("mode") == "router"
    assert all(e.startswith("tls/") for e in get("listen/endpoints"))
    assert get("transport/link/protocols") == ["tls"]
    tls = get("transport/link/tls")
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] and tls["listen_certificate"]
    assert tls["listen_private_key"].startswith("/run/credentials/")  # secrets through LoadCredential=
    assert get("transport/auth/usrpwd/dictionary_file").startswith("/run/credentials/")
    assert get("scouting/multicast/enabled") is False and get("scouting/gossip/enabled") is False
    assert get("adminspace/enabled") is False
    cell = zenoh.Config.from_file(str(REPO / "deploy" / "zenoh" / "cell.json5"))
    assert json.loads(cell.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(cell.get_json("transport/auth/usrpwd/user")) == CELL


@pytest.mark.skipif(shutil.which("openssl") is None, reason="the openssl CLI makes the certificates")
def test_make_certs(tmp_path: Path) -> None:
    script = REPO / "deploy" / "zenoh" / "make-certs.sh"
    out = tmp_path / "certs"
    subprocess.run(["bash", str(script), str(out), "router=router.plant.example,IP:10.0.0.2", "cell-a"],
                   check=True, capture_output=True, timeout=60)
    ca = (out / "ca.pem").read_bytes()
    subprocess.run(["bash", str(script), str(out), "viewer"], check=True, capture_output=True, timeout=60)
    assert (out / "ca.pem").read_bytes() == ca, "the CA is reused"
    for name in ("router", "cell-a", "viewer"):
        key = out / f"{name}-key.pem"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
        assert key.read_text().startswith(PEM_KEY)  # PKCS#8, what rustls reads
        for purpose in ("sslserver", "sslclient"):
            r = subprocess.run(["openssl", "verify", "-purpose", purpose, "-CAfile", str(out / "ca.pem"),
                                str(out / f"{name}.pem")], capture_output=True, text=True)
            assert r.returncode == 0 and ": OK" in r.stdout, r.stderr
    text = subprocess.run(["openssl", "x509", "-in", str(out / "router.pem"), "-noout", "-subject", "-ext",
                           "subjectAltName"], capture_output=True, text=True, check=True).stdout
    assert "CN = router" in text and "DNS:router.plant.example" in text and "IP Address:10.0.0.2" in text
    assert stat.S_IMODE((out / "ca-key.pem").stat().st_mode) == 0o600
    bad = subprocess.run(["bash", str(script), str(out), "bad/name"], capture_output=True, text=True)
    assert bad.returncode == 2 and "bad name" in bad.stderr


def test_no_private_key_is_committed() -> None:
    listing = subprocess.run(["git", "ls-files", "deploy", "docs", "tests"], cwd=REPO, capture_output=True, text=True)
    if listing.returncode != 0:
        pytest.skip("not a git checkout: nothing is committed here")
    files = listing.stdout.split()
    for name in files:
        path = REPO / name
        if path.suffix in {".pem", ".key", ".p12", ".pfx"}:
            pytest.fail(f"{name}: key material in the repository")
        if path.is_file() and path.stat().st_size < 1_000_000:
            text = path.read_text(errors="ignore")
            assert not ANY_PEM_KEY.search(text), name


# --- the daemon's own checks stand behind the network's -----------------------------------------------
def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, Any]]:
    from calsvc.config import ZenohConfig, parse_config
    from calsvc.daemon import Daemon

    endpoint = _free_endpoint()
    config = parse_config({
        "service": {"state_dir": str(tmp_path_factory.mktemp("sec")), "zenoh": {"listen": [endpoint]}},
        "cells": {CELL: {"robot": {"driver": "sim", "world": "sec"},
                         "instruments": [{"driver": "sim", "world": "sec", "instrument": "romer"}],
                         "model": {"robot": "irb2000"}, "sim": {"preset": "motta", "world": "sec"}}}})
    d = Daemon(config).start()
    session = zenoh.open(ZenohConfig(listen=[], connect=[endpoint]).to_zenoh())
    yield d, session
    session.close()
    d.stop()


MALFORMED = ((b"\xff\xfe\x00", {"bad_request"}), (b"{not json", {"bad_request"}),
             (b"[1, 2, 3]", {"bad_request"}), (b'"READY=1"', {"bad_request"}),
             (json.dumps({"no_such_field": 1}).encode(), {"invalid"}),
             (json.dumps({"campaign": {"$ne": None}}).encode(), {"invalid"}),
             (b'{"positions": [[1e308, 1e308, 1e308]], "seed": "x"}', {"invalid"}))


@pytest.mark.parametrize("suffix", sorted((READ | CONTROL) - {keys.ESTOP}))
def test_every_queryable_rejects_malformed_requests(daemon: tuple[Any, Any], suffix: str) -> None:
    _d, session = daemon
    key = keys.key(CELL, suffix)
    for payload, codes in ((b"\xff\xfe\x00", {"bad_request"}), (b"{not json", {"bad_request"}),
                           (b"[1, 2, 3]", {"bad_request"}), (b'"READY=1"', {"bad_request"}),
                           (json.dumps({"no_such_field": 1}).encode(), {"invalid"}),
                           (json.dumps({"campaign": {"$ne": None}}).encode(), {"invalid"}),
                           (b'{"positions": [[1e308, 1e308, 1e308]], "seed": "x"}', {"invalid"})):
        with pytest.raises(RpcError) as err:
            call_raw(session, key, payload, timeout=5)
        assert err.value.code in codes, (suffix, payload, err.value)
    listing = call_raw(session, keys.key(CELL, keys.CAMPAIGN_LIST), b"{}")
    assert listing == {"campaigns": []}, "no malformed request started anything"
    assert call_raw(session, keys.key(CELL, keys.STATUS), b"")["state"] == "idle"


def test_the_estop_is_never_refused_for_its_payload(daemon: tuple[Any, Any]) -> None:
    """The one exception: an e-stop is served whatever it carries (tests/test_operations.py checks it
    stops a moving campaign); malformed payloads change nothing else."""
    _d, session = daemon
    for payload, _codes in MALFORMED:
        ack = call_raw(session, keys.key(CELL, keys.ESTOP), payload, timeout=5)
        assert ack["ok"] and ack["message"] == "robot stopped", (payload, ack)
    assert call_raw(session, keys.key(CELL, keys.CAMPAIGN_LIST), b"{}") == {"campaigns": []}
