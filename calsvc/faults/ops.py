"""Operations scenarios behind ``benchmarks/faults.py --only estop,races,journal,disk`` and
tests/test_operations.py: the e-stop whatever its payload, pause || resume races, a journal that lost
data, a full or read-only state dir. Each returns plain figures; the tests run small sizes.

All of them run a simulated Motta cell in-process (sim drivers, instantaneous motion) behind a real
zenoh session on a free loopback port, and count the moves the simulated world receives.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from calsvc.bus import keys
from calsvc.bus.messages import Ack, CampaignInfo, CampaignRef, CampaignStart
from calsvc.bus.rpc import RpcError, call, call_raw
from calsvc.campaign.plans import RandomPlan
from calsvc.config import ZenohConfig, parse_config
from calsvc.daemon import Daemon
from calsvc.faults.scenarios import free_endpoint

CELL = "motta"


def sim_cell(world: str, **extra: Any) -> dict[str, Any]:
    cell: dict[str, Any] = {
        "robot": {"driver": "sim", "world": world},
        "instruments": [{"driver": "sim", "world": world, "instrument": "romer"}],
        "model": {"robot": "irb2000"}, "markers": {"tcp": [0.0, 0.0, 0.05]}, "measure": {"repeats": 1},
        "sim": {"preset": "motta", "seed": 1, "world": world}}
    cell.update(extra)
    return cell


@dataclass
class Cell:
    """A running in-process daemon with one sim cell, a client session and the world's move count."""

    daemon: Daemon
    session: Any
    endpoint: str
    moves: list[int] = field(default_factory=lambda: [0])

    @property
    def runtime(self) -> Any:
        return self.daemon.cells[CELL]

    def key(self, suffix: str) -> str:
        return keys.key(CELL, suffix)

    def info(self, cid: str | None = None) -> CampaignInfo:
        return call(self.session, self.key(keys.CAMPAIGN_STATUS), CampaignRef(campaign=cid), CampaignInfo)

    def start(self, poses: int, seed: int = 1) -> CampaignInfo:
        request = CampaignStart(calibration=[RandomPlan(count=poses, seed=seed)], validation=[], seed=seed,
                                identify=False)
        return call(self.session, self.key(keys.CAMPAIGN_START), request, CampaignInfo, timeout=60)

    def wait(self, cid: str, statuses: tuple[str, ...], timeout: float) -> CampaignInfo:
        deadline = time.monotonic() + timeout
        while True:
            info = self.info(cid)
            if info.status in statuses:
                return info
            if time.monotonic() > deadline:
                raise AssertionError(f"campaign {cid} stuck in {info.status} ({info.reason}), wanted {statuses}")
            time.sleep(0.01)

    def wait_moves(self, at_least: int, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while self.moves[0] < at_least:
            if time.monotonic() > deadline:
                raise AssertionError(f"only {self.moves[0]} moves, wanted {at_least}")
            time.sleep(0.002)


@contextmanager
def sim_daemon(state_dir: Path, **extra: Any) -> Iterator[Cell]:
    """A daemon on ``state_dir`` serving one sim cell; its world counts every move it receives."""
    endpoint = free_endpoint()
    world = f"ops-{uuid.uuid4().hex[:8]}"
    config = parse_config({"service": {"state_dir": str(state_dir), "zenoh": {"listen": [endpoint]}},
                           "cells": {CELL: sim_cell(world, **extra)}})
    daemon = Daemon(config).start()
    session = zenoh.open(ZenohConfig(listen=[], connect=[endpoint]).to_zenoh())
    cell = Cell(daemon, session, endpoint)
    w = daemon.cells[CELL].world
    original = w.move_joints

    def counted(q: Any) -> Any:
        cell.moves[0] += 1
        return original(q)

    w.move_joints = counted
    try:
        yield cell
    finally:
        session.close()  # type: ignore[no-untyped-call]
        daemon.stop()


# --- e-stop whatever its payload ------------------------------------------------------------------
ESTOP_PAYLOADS: list[tuple[str, bytes]] = [
    ("empty", b""), ("{}", b"{}"), ('{"reason":"collision"}', b'{"reason": "collision"}'),
    ("STOP", b"STOP"), ("[]", b"[]"), ("non-UTF-8", b"\xff\xfe\x00stop"), ('{"reason":7}', b'{"reason": 7}'),
    ("1000-deep JSON", b"[" * 1000 + b"]" * 1000), ("1 MB", b"x" * 2**20),
]


def estop_payloads(workdir: Path, window: float = 0.3, poses: int = 2000) -> list[dict[str, Any]]:
    """For each payload: a campaign moving, the e-stop sent, the reply, the moves after the reply."""
    out = []
    with sim_daemon(workdir / "estop") as cell:
        info = cell.start(poses)
        for name, payload in ESTOP_PAYLOADS:
            cell.wait_moves(cell.moves[0] + 5, timeout=30)
            t0 = time.perf_counter()
            try:
                ack = Ack.model_validate(call_raw(cell.session, cell.key(keys.ESTOP), payload))
                answer = "ok" if ack.ok else f"not ok: {ack.message}"
            except RpcError as exc:
                answer = f"{exc.code}: {exc.message}"
            latency = time.perf_counter() - t0
            at_reply = cell.moves[0]
            deadline = time.monotonic() + window
            while time.monotonic() < deadline:  # a measurement window, not a synchronisation
                time.sleep(0.01)
            status = cell.info(info.id)
            out.append({"payload": name, "answer": answer, "reply_seconds": latency, "status": status.status,
                        "reason": status.reason, "moves_after_reply": cell.moves[0] - at_reply})
            call(cell.session, cell.key(keys.CAMPAIGN_RESUME), CampaignRef(campaign=info.id), CampaignInfo)
    return out


# --- pause || resume races --------------------------------------------------------------------------
def pause_resume_races(workdir: Path, races: int, window: float = 0.01, poses: int = 2000) -> dict[str, Any]:
    """``races`` times: pause and resume sent at once from two client sessions. Then the campaign's
    status, the journal's and the runner's gate must agree, and a campaign that says paused must not
    move (moves counted over ``window`` seconds after both replies)."""
    other_sessions = []
    disagree = moving_paused = ended_paused = 0
    campaigns = 1
    t_start = time.perf_counter()
    with sim_daemon(workdir / "races") as cell:
        other = zenoh.open(ZenohConfig(listen=[], connect=[cell.endpoint]).to_zenoh())
        other_sessions.append(other)
        info = cell.start(poses)
        for _ in range(races):
            runner = cell.runtime.runner
            if runner is None or not runner.alive or runner.campaign != info.id:  # it ended: a fresh one
                campaigns += 1
                info = cell.start(poses, seed=campaigns)
                runner = cell.runtime.runner
            barrier = threading.Barrier(2)

            def send(session: Any, suffix: str, cid: str = info.id, b: threading.Barrier = barrier) -> None:
                b.wait()
                with contextlib.suppress(RpcError):  # not found once the campaign ended: counted as it stands
                    call(session, cell.key(suffix), CampaignRef(campaign=cid), CampaignInfo, timeout=10)

            threads = [threading.Thread(target=send, args=(cell.session, keys.CAMPAIGN_PAUSE)),
                       threading.Thread(target=send, args=(other, keys.CAMPAIGN_RESUME))]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            status = cell.info(info.id)
            row = cell.daemon.journal.campaign(info.id) if cell.daemon.journal is not None else None
            if runner.paused != (runner.status == "paused") or row is None or row.status != runner.status:
                disagree += 1  # the gate, the runner's status and the journal's must agree
            if status.status == "paused":
                ended_paused += 1
                before = cell.moves[0]
                deadline = time.monotonic() + window
                while time.monotonic() < deadline:  # a measurement window
                    time.sleep(0.001)
                if cell.moves[0] != before:
                    moving_paused += 1
                call(cell.session, cell.key(keys.CAMPAIGN_RESUME), CampaignRef(campaign=info.id), CampaignInfo)
        for s in other_sessions:
            s.close()  # type: ignore[no-untyped-call]
    return {"races": races, "ended_paused": ended_paused, "moving_while_paused": moving_paused,
            "state_disagreements": disagree, "seconds": time.perf_counter() - t_start}


# --- a journal that lost data -----------------------------------------------------------------------
def journal_loss(workdir: Path) -> dict[str, str]:
    """Three ways to lose the journal's data after a crash; each must be refused at start, one line."""
    from calsvc.campaign.journal import Journal, JournalError
    from calsvc.daemon import check_results

    out: dict[str, str] = {}
    base = workdir / "journal-loss"
    with sim_daemon(base / "state") as cell:
        info = cell.start(30)
        cell.wait(info.id, ("done",), timeout=60)
        # A second campaign still in the -wal when "the power goes": copy the files as a crash leaves them.
        second = cell.start(30, seed=2)
        cell.wait(second.id, ("done",), timeout=60)
        shutil.copytree(base / "state", base / "crashed", ignore=shutil.ignore_patterns("daemon.lock"))
    (base / "crashed" / "results" / CELL / info.id).mkdir(parents=True, exist_ok=True)
    def empty_everything(d: Path) -> None:
        (d / "journal.sqlite").write_bytes(b"")
        (d / "journal.sqlite-wal").unlink(missing_ok=True)
        (d / "journal.sqlite.meta").unlink()

    cases: dict[str, Callable[[Path], object]] = {
        "-wal deleted": lambda d: (d / "journal.sqlite-wal").unlink(missing_ok=True),
        "journal truncated to 0 bytes": lambda d: (d / "journal.sqlite").write_bytes(b""),
        "journal and sidecar replaced by an empty journal": empty_everything,
    }
    for name, damage in cases.items():
        state = base / name.replace(" ", "-")
        shutil.copytree(base / "crashed", state)
        damage(state)
        try:
            journal = Journal(state / "journal.sqlite")
            try:
                check_results(journal, state)
                out[name] = "accepted (SILENT LOSS)"
            finally:
                journal.close()
        except JournalError as exc:
            out[name] = f"refused: {str(exc).splitlines()[0]}"
    return out


# --- a full or read-only state dir -------------------------------------------------------------------
def disk_full(workdir: Path, poses: int = 60, fill_at: int = 20) -> dict[str, Any]:
    """The journal's file system fills at pose ``fill_at`` (SQLite's own SQLITE_FULL, via max_page_count),
    then is freed; and a state dir that turns read-only before a move. Figures: the pause and its
    reason, moves made while nothing could be recorded, and the campaign after resume."""
    out: dict[str, Any] = {}
    with sim_daemon(workdir / "disk-full") as cell:
        journal = cell.daemon.journal
        assert journal is not None
        info = cell.start(poses)
        cell.wait(info.id, ("paused", "running", "done"), timeout=30)
        while cell.info(info.id).measured < fill_at:
            time.sleep(0.002)
        with journal._lock:  # the disk is full from now on: no new page can be allocated
            pages = journal._db.execute("PRAGMA page_count").fetchone()[0]
            journal._db.execute(f"PRAGMA max_page_count={pages}")
        paused = cell.wait(info.id, ("paused", "failed"), timeout=30)
        moves_at_pause = cell.moves[0]
        time.sleep(0.2)  # a measurement window: nothing moves while paused
        idle_moves = cell.moves[0] - moves_at_pause
        refused = ""
        try:  # still full: resume re-measures the pending pose, which cannot be recorded -> paused again
            call(cell.session, cell.key(keys.CAMPAIGN_RESUME), CampaignRef(campaign=info.id), CampaignInfo)
            again = cell.wait(info.id, ("paused", "failed"), timeout=30)
            refused = again.reason
        except RpcError as exc:
            refused = exc.message
        resume_moves = cell.moves[0] - moves_at_pause - idle_moves
        with journal._lock:  # space freed
            journal._db.execute("PRAGMA max_page_count=1073741823")
        call(cell.session, cell.key(keys.CAMPAIGN_RESUME), CampaignRef(campaign=info.id), CampaignInfo)
        final = cell.wait(info.id, ("done", "failed"), timeout=60)
        obs = journal.observations(info.id, "calibration")
        out["full"] = {"paused_status": paused.status, "reason": paused.reason,
                       "moves_while_paused_full": idle_moves, "resume_while_full": refused,
                       "moves_of_that_resume": resume_moves,
                       "final": final.status, "measured": final.measured, "skipped": final.skipped,
                       "total": final.total, "observation_poses": 0 if obs is None else int(len(set(obs.pose)))}
        # Read-only: the state dir says it cannot be written before the next move.
        ro = cell.start(poses, seed=3)
        cell.wait_moves(cell.moves[0] + 5, timeout=30)
        problem = "state dir is on a read-only file system (simulated)"
        journal.writable = lambda: problem  # type: ignore[method-assign]
        paused_ro = cell.wait(ro.id, ("paused",), timeout=30)
        moves_ro = cell.moves[0]
        try:
            call(cell.session, cell.key(keys.CAMPAIGN_RESUME), CampaignRef(campaign=ro.id), CampaignInfo)
            resume_ro = "accepted"
        except RpcError as exc:
            resume_ro = f"{exc.code}: {exc.message}"
        moves_after = cell.moves[0] - moves_ro
        del journal.writable  # writable again
        call(cell.session, cell.key(keys.CAMPAIGN_RESUME), CampaignRef(campaign=ro.id), CampaignInfo)
        final_ro = cell.wait(ro.id, ("done", "failed"), timeout=60)
        out["read_only"] = {"reason": paused_ro.reason, "resume_while_read_only": resume_ro,
                            "moves_while_read_only": moves_after, "final": final_ro.status,
                            "measured": final_ro.measured, "skipped": final_ro.skipped, "total": final_ro.total}
    return out


def main() -> None:  # pragma: no cover - a quick manual run
    import sys
    import tempfile

    tmp = Path(tempfile.mkdtemp())
    which = sys.argv[1] if len(sys.argv) > 1 else "races"
    runs: dict[str, Callable[[], Any]] = {"races": lambda: pause_resume_races(tmp, 50),
                                          "estop": lambda: estop_payloads(tmp),
                                          "journal": lambda: journal_loss(tmp), "disk": lambda: disk_full(tmp)}
    result = runs[which]()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
