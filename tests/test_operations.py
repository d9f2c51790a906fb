"""Operations hardening (issue 16), each adversarial case a regression test: the e-stop whatever its
payload, pause || resume races, bounded starts, no unattended resume, strict requests, the journal
checked against the state dir, checksums, a full or read-only state dir, one daemon per state dir,
device-call deadlines and reopened links."""

from __future__ import annotations

import json
import os
import sqlite3
import threading
from pathlib import Path
from typing import Any

import pytest

from calsvc.bus import keys
from calsvc.bus.messages import CampaignAbort, CampaignInfo, CampaignRef, CampaignStart, CellState
from calsvc.bus.rpc import RequestError, RpcError, call, call_raw, parse_request
from calsvc.campaign import cell as cell_module
from calsvc.campaign.cell import MAX_IK_POSES, RESTART_REASON
from calsvc.campaign.journal import Journal, JournalCorrupt, JournalError, ObservationRow
from calsvc.campaign.plans import GridPlan, PlannedPose, RandomPlan
from calsvc.cli.main import main
from calsvc.config import parse_config
from calsvc.daemon import Daemon, StateDirInUse
from calsvc.faults import ops


# --- safety ---------------------------------------------------------------------------------------
def test_estop_stops_whatever_its_payload(tmp_path: Path) -> None:
    results = ops.estop_payloads(tmp_path, window=0.05, poses=600)
    assert [r["payload"] for r in results] == [name for name, _ in ops.ESTOP_PAYLOADS]
    for r in results:
        assert r["answer"] == "ok" and r["status"] == "paused", r
        assert r["moves_after_reply"] <= 1, r  # at most the move already on its way when the reply left
    reasons = {r["payload"]: r["reason"] for r in results}
    assert reasons['{"reason":"collision"}'] == "emergency stop: collision"
    assert reasons["STOP"] == "emergency stop requested"


def test_pause_and_resume_sent_together_leave_state_and_gate_agreeing(tmp_path: Path) -> None:
    fig = ops.pause_resume_races(tmp_path, races=40, window=0.005, poses=600)
    assert fig["state_disagreements"] == 0 and fig["moving_while_paused"] == 0, fig
    assert 0 < fig["ended_paused"] < fig["races"], fig  # both orders happened: the race was real


def test_a_start_that_cannot_be_expanded_in_time_is_refused_and_never_runs(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    with ops.sim_daemon(tmp_path / "state") as cell:
        grid = CampaignStart(calibration=[GridPlan(min=(0.5, -0.5, 0.5), max=(1.0, 0.5, 1.2), counts=(40, 20, 20))],
                             validation=[])
        with pytest.raises(RpcError) as err:
            call(cell.session, cell.key(keys.CAMPAIGN_START), grid, CampaignInfo, timeout=30)
        assert err.value.code == "invalid" and f"at most {MAX_IK_POSES}" in err.value.message
        monkeypatch.setattr(cell_module, "PLAN_SECONDS", 0.0)
        with pytest.raises(RpcError) as err:
            cell.start(50)
        assert err.value.code == "invalid" and "expanding the plans took over 0 s" in err.value.message
        assert cell.daemon.journal is not None and cell.daemon.journal.campaigns() == []
        assert cell.moves[0] == 0


def test_a_restarted_daemon_waits_for_resume_unless_the_cell_says_auto_resume(tmp_path: Path) -> None:
    state = tmp_path / "state"
    with ops.sim_daemon(state) as cell:
        info = cell.start(600)
        cell.wait_moves(5, timeout=30)
    # The daemon stopped mid-campaign (SIGTERM checkpoint; a reboot or kill -9 leaves the same journal).
    with ops.sim_daemon(state) as cell:
        runner = cell.runtime.runner
        assert runner is not None and runner.paused
        status = call(cell.session, cell.key(keys.STATUS), None, CellState)
        assert status.state == "paused" and status.message == RESTART_REASON and status.campaign == info.id
        assert cell.info(info.id).reason == RESTART_REASON
        assert cell.moves[0] == 0
        resumed = call(cell.session, cell.key(keys.CAMPAIGN_RESUME), CampaignRef(campaign=info.id), CampaignInfo)
        assert resumed.status == "running"
        cell.wait_moves(3, timeout=30)
    with ops.sim_daemon(state, auto_resume=True) as cell:
        runner = cell.runtime.runner
        assert runner is not None and not runner.paused and runner.status == "running"
        call(cell.session, cell.key(keys.CAMPAIGN_ABORT), CampaignAbort(campaign=info.id), CampaignInfo, timeout=35)


STRICT_CASES = [
    ({"calibration": [{"kind": "joints", "poses": [[True] * 6]}]}, "calibration.0.joints.poses.0.0"),
    ({"seed": "0"}, "seed"),
    ({"calibration": [{"kind": "random", "count": "10"}]}, "calibration.0.random.count"),
    ({"seed": 2**64}, "seed"),
    ({"calibration": [{"kind": "random", "count": 5, "seed": 2**64}]}, "calibration.0.random.seed"),
    ({"calibration": [{"kind": "random", "count": 5, "space": "cartesian", "box_min": [0.5, "NaN", 1],
                       "box_max": [1, 1, 1]}]}, "calibration.0.random.box_min.1"),
    ({"calibration": [{"kind": "file", "path": "a\u0000b.csv"}]}, "calibration.0.file.path"),
    ({"name": "x" * 201}, "name"),
]


@pytest.mark.parametrize(("body", "field"), STRICT_CASES)
def test_requests_are_strict_and_bounded(body: dict[str, Any], field: str) -> None:
    text = json.dumps(body).replace('"NaN"', "NaN")
    with pytest.raises(RequestError) as err:
        parse_request(text.encode(), CampaignStart)
    assert err.value.code == "invalid" and str(err.value).startswith(field + ":"), err.value


def test_unparseable_bodies_are_bad_requests_never_exceptions() -> None:
    for payload, text in [(b"[" * 1000 + b"]" * 1000, "nested too deep"), (b"{" * 10, "not JSON"),
                          (b'{"seed": ' + b"[" * 1000 + b"]" * 1000 + b"}", "nested too deep"),
                          (b"[1]", "JSON object"), (b"\xff", "UTF-8")]:
        with pytest.raises(RequestError) as err:
            parse_request(payload, CampaignStart)
        assert err.value.code == "bad_request" and text in str(err.value)
    with pytest.raises(RequestError) as err:
        parse_request(json.dumps({"reason": "x" * 10_000_000}).encode(), CampaignAbort)
    assert str(err.value).startswith("reason:")
    assert parse_request(b'{"calibration": [{"kind": "random", "count": 5}], "seed": 3}', CampaignStart).seed == 3


# --- data -----------------------------------------------------------------------------------------
def test_a_journal_that_lost_data_is_refused_at_start(tmp_path: Path) -> None:
    out = ops.journal_loss(tmp_path)
    assert len(out) == 3
    for case, verdict in out.items():
        assert verdict.startswith("refused: "), (case, verdict)
        assert "\n" not in verdict
    assert "recorded 2 at generation" in out["-wal deleted"]
    assert "does not know" in out["journal and sidecar replaced by an empty journal"]


def test_serve_refuses_a_journal_that_lost_data_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    state = tmp_path / "state"
    (state / "results" / "motta" / "motta-0badc0de").mkdir(parents=True)
    config = tmp_path / "calsvc.toml"
    config.write_text(f'[service]\nstate_dir = "{state}"\n[service.zenoh]\nlisten = ["{ops.free_endpoint()}"]\n'
                      '[cells.motta]\nrobot = {driver = "sim", world = "t-loss"}\n'
                      'instruments = [{driver = "sim", world = "t-loss", instrument = "romer"}]\n'
                      'model = {robot = "irb2000"}\n[cells.motta.sim]\nworld = "t-loss"\n')
    assert main(["serve", "--config", str(config)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "motta-0badc0de" in err and "Traceback" not in err, err


def _journal_with_one_pose(path: Path) -> Journal:
    journal = Journal(path)
    journal.create("c1", "motta", 0, {}, [PlannedPose("calibration", "r", (0.1,) * 6)], {})
    row = ObservationRow("romer", "tcp", (0.1,) * 6, (1.0, 2.0, 3.0), 1e-5, 2e-6, 3)
    journal.record_pose("c1", 0, [row], {}, 1)
    return journal


def test_a_flipped_bit_in_a_stored_value_fails_its_checksum(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    journal = _journal_with_one_pose(tmp_path / "journal.sqlite")
    assert journal.observations("c1", "calibration") is not None
    journal.close()
    db = sqlite3.connect(tmp_path / "journal.sqlite")
    import struct

    (x,) = db.execute("SELECT x FROM observations").fetchone()
    bits = struct.unpack("<Q", struct.pack("<d", x))[0] ^ (1 << 20)  # one bit of the mantissa
    db.execute("UPDATE observations SET x=?", (struct.unpack("<d", struct.pack("<Q", bits))[0],))
    db.commit()
    db.close()
    journal = Journal(tmp_path / "journal.sqlite")
    with pytest.raises(JournalCorrupt, match="pose 0 \\(romer/tcp\\)"):
        journal.observations("c1", "calibration")
    journal.close()
    assert main(["campaign", "export", "--journal", str(tmp_path / "journal.sqlite"), "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "checksum" in err
    assert not list(tmp_path.glob("*.csv"))


def test_export_never_writes_into_the_journal_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "some.csv"
    csv.write_text("pose,q1\n0,0.1\n")
    before = csv.read_bytes()
    assert main(["campaign", "export", "--journal", str(csv), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a calsvc journal" in err
    assert csv.read_bytes() == before and not (tmp_path / "out").exists()
    journal = _journal_with_one_pose(tmp_path / "j.sqlite")
    journal.close()
    before = (tmp_path / "j.sqlite").read_bytes()
    assert main(["campaign", "export", "--journal", str(tmp_path / "j.sqlite"), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "c1-calibration.csv").exists()
    assert (tmp_path / "j.sqlite").read_bytes() == before
    with pytest.raises(JournalError, match="not a calsvc journal"):
        Journal(csv, readonly=True)


def test_a_full_or_read_only_state_dir_pauses_and_resumes_without_loss(tmp_path: Path) -> None:
    fig = ops.disk_full(tmp_path, poses=40, fill_at=10)
    full, ro = fig["full"], fig["read_only"]
    assert full["paused_status"] == "paused" and "database or disk is full" in full["reason"], full
    assert "stays pending" in full["reason"] and full["moves_while_paused_full"] == 0
    assert full["final"] == "done" and full["measured"] + full["skipped"] == full["total"] == 40
    assert full["observation_poses"] == full["measured"]  # every measured pose has its observations, once
    assert "read-only" in ro["reason"] and ro["moves_while_read_only"] == 0
    assert "cannot resume" in ro["resume_while_read_only"]
    assert ro["final"] == "done" and ro["measured"] + ro["skipped"] == ro["total"] == 40


def test_one_daemon_per_state_dir(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    state = tmp_path / "state"
    with ops.sim_daemon(state):
        config = parse_config({"service": {"state_dir": str(state), "zenoh": {"listen": [ops.free_endpoint()]}},
                               "cells": {"motta": ops.sim_cell("t-lock")}})
        second = Daemon(config)
        with pytest.raises(StateDirInUse, match=f"in use by pid {os.getpid()}"):
            second.start()
        second.stop()
        path = tmp_path / "calsvc.toml"
        path.write_text(f'[service]\nstate_dir = "{state}"\n[cells.motta]\nrobot = {{driver = "sim"}}\n'
                        'instruments = [{driver = "sim", instrument = "romer"}]\nmodel = {robot = "irb2000"}\n'
                        '[cells.motta.sim]\npreset = "motta"\n')
        assert main(["serve", "--config", str(path)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"in use by pid {os.getpid()}" in err
    with ops.sim_daemon(state):  # released with the daemon
        pass


# --- devices --------------------------------------------------------------------------------------
def test_a_device_call_past_its_deadline_faults_the_device_and_pauses(tmp_path: Path) -> None:
    deadline = 0.3
    with ops.sim_daemon(tmp_path / "state", measure={"repeats": 1, "device_timeout": deadline}) as cell:
        robot = cell.runtime.devices.robot
        release = threading.Event()
        original = robot.read_joints
        hang = [False]

        def read_joints() -> Any:
            if hang[0]:
                release.wait(30)  # the controller goes silent; the driver's own timeout never fires
            return original()

        robot.read_joints = read_joints
        info = cell.start(200)
        cell.wait_moves(5, timeout=30)
        hang[0] = True
        paused = cell.wait(info.id, ("paused",), timeout=20 * deadline + 10)
        assert "DeviceHung" in paused.reason and f"within {deadline:g} s" in paused.reason, paused.reason
        state = call(cell.session, cell.key(keys.STATUS), None, CellState)
        robot_state = next(d for d in state.devices if d.name == "robot")
        assert robot_state.state == "fault" and "DeviceHung" in robot_state.message
        hang[0] = False
        release.set()
        call(cell.session, cell.key(keys.CAMPAIGN_RESUME), CampaignRef(campaign=info.id), CampaignInfo)
        final = cell.wait(info.id, ("done",), timeout=60)
        assert final.measured + final.skipped == 200


def test_resume_reopens_a_link_that_died_and_status_shows_it(tmp_path: Path) -> None:
    from tests.test_daemon import emulator_cell

    endpoint = ops.free_endpoint()
    cell = emulator_cell()
    cell["instruments"][0].update(timeout=0.1, retries=1)
    cell["retries"] = {"device": 1, "delay": 0.0}
    config = parse_config({"service": {"state_dir": str(tmp_path), "zenoh": {"listen": [endpoint]}},
                           "cells": {"motta": cell}})
    d = Daemon(config).start()
    import zenoh

    from calsvc.config import ZenohConfig

    session = zenoh.open(ZenohConfig(listen=[], connect=[endpoint]).to_zenoh())
    try:
        romer = next(e for e in d.cells["motta"].emulators if e.name == "romer")
        request = CampaignStart(calibration=[RandomPlan(count=20, seed=2)], validation=[], identify=False)
        info = call(session, keys.key("motta", keys.CAMPAIGN_START), request, CampaignInfo, timeout=30)
        ref = CampaignRef(campaign=info.id)
        c = ops.Cell(d, session, endpoint)
        c.wait_moves(0, timeout=1)
        deadline = 30.0
        import time

        end = time.monotonic() + deadline
        while c.info(info.id).measured < 3:
            assert time.monotonic() < end
            time.sleep(0.01)
        romer.stop()  # the arm's link dies
        paused = c.wait(info.id, ("paused",), timeout=30)
        state = call(session, keys.key("motta", keys.STATUS), None, CellState)
        arm = next(x for x in state.devices if x.kind == "instrument")
        assert arm.state == "fault" and arm.message, state.devices  # not "ready"
        assert paused.reason
        romer.start()  # it comes back (on a new pty: the reopened link follows it)
        call(session, keys.key("motta", keys.CAMPAIGN_RESUME), ref, CampaignInfo, timeout=30)
        final = c.wait(info.id, ("done",), timeout=60)
        assert final.measured + final.skipped == 20 and final.pending == 0
    finally:
        session.close()
        d.stop()


def test_estop_reason_is_bounded_and_printable(tmp_path: Path) -> None:
    with ops.sim_daemon(tmp_path / "state") as cell:
        info = cell.start(600)
        cell.wait_moves(3, timeout=30)
        call_raw(cell.session, cell.key(keys.ESTOP), json.dumps({"reason": "bump\n\x00" + "y" * 5000}))
        reason = cell.info(info.id).reason
        assert reason.startswith("emergency stop: bump") and len(reason) < 250 and "\x00" not in reason


# --- deployment -----------------------------------------------------------------------------------
def test_local_only_with_credentials_refuses_a_client_without_them(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    creds = tmp_path / "credentials.txt"
    creds.write_text("operator:pw-operator\n")
    creds.chmod(0o600)
    endpoint = ops.free_endpoint()
    config = parse_config({"service": {"state_dir": str(tmp_path / "state"),
                                       "zenoh": {"listen": [endpoint], "credentials": str(creds)}},
                           "cells": {"motta": ops.sim_cell("t-creds")}})
    d = Daemon(config).start()
    try:
        mine = tmp_path / "mine.txt"
        mine.write_text("operator:pw-operator\n")
        assert main(["status", "--connect", endpoint, "--credentials", str(mine), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["cell"] == "motta"
        wrong = tmp_path / "wrong.txt"
        wrong.write_text("operator:guess\n")
        for extra in ([], ["--credentials", str(wrong)]):
            assert main(["status", "--connect", endpoint, "--timeout", "0.5", *extra]) == 2
            assert "no calsvc daemon answers" in capsys.readouterr().err
    finally:
        d.stop()


# --- errors and output ----------------------------------------------------------------------------
def test_skip_reasons_show_in_list_status_summary_and_the_report(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    from calsvc.campaign.plans import JointsPlan

    beyond = [0.0, 0.2, 2.0, 0.0, 0.5, 0.0]  # joint 3 beyond its limit: skipped, never sent
    with ops.sim_daemon(tmp_path / "state") as cell:
        request = CampaignStart(calibration=[RandomPlan(count=40, seed=4), JointsPlan(poses=[beyond])],
                                validation=[RandomPlan(count=10, seed=5)], seed=4)
        info = call(cell.session, cell.key(keys.CAMPAIGN_START), request, CampaignInfo, timeout=60)
        final = cell.wait(info.id, ("done", "failed"), timeout=120)
        assert final.status == "done", final.reason
        assert final.skipped >= 1 and any("joint limits" in r for r in final.skip_reasons), final.skip_reasons
        assert main(["campaign", "list", "--connect", cell.endpoint]) == 0
        out = capsys.readouterr().out
        assert any(line.strip().startswith("skipped 1: ") and "joint limits" in line for line in out.splitlines()), out
        report = json.loads((Path(str(final.result_dir)) / "report.json").read_text())
        assert sum(report["skipped"].values()) == final.skipped  # the HTML report lists them from here


def test_a_damaged_row_is_found_when_the_campaign_is_taken_back_before_anything_moves(tmp_path: Path) -> None:
    state = tmp_path / "state"
    with ops.sim_daemon(state) as cell:
        info = cell.start(600)
        cell.wait_moves(5, timeout=30)
    db = sqlite3.connect(state / "journal.sqlite")
    db.execute("UPDATE observations SET y = y + 1e-9 WHERE pose = (SELECT MIN(pose) FROM observations)")
    db.commit()
    db.close()
    with ops.sim_daemon(state) as cell:
        failed = cell.wait(info.id, ("failed",), timeout=30)
        assert "checksum" in failed.reason and "pose 0" in failed.reason, failed.reason
        assert cell.moves[0] == 0
