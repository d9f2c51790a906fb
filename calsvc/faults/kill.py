"""SIGKILL the daemon at random moments of a campaign, restart it, and let it finish.

``run_campaign(workdir, kills=K, seed=S)`` writes a config for a simulated Motta cell served by
the ABB S3 and ROMER emulators on pty links (zero-time motion), starts the daemon in a subprocess
(``python -m calsvc.faults.serve``), starts a campaign over zenoh and, K times, waits a random
number of newly measured poses plus a random fraction of a pose, kills the daemon with SIGKILL
and starts it again. It returns the campaign's exported observation CSVs and what each kill saw.
With ``kills=0`` it is the uninterrupted reference run.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calsvc.bus import keys
from calsvc.bus.messages import (
    CampaignInfo,
    CampaignRef,
    CampaignResults,
    CampaignStart,
    CellState,
    PoseInfo,
    ResultsRequest,
)
from calsvc.bus.rpc import RpcError, call
from calsvc.campaign.journal import Journal
from calsvc.campaign.plans import RandomPlan
from calsvc.config import ZenohConfig

CELL = "motta"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def toml_value(value: Any) -> str:
    """A TOML value for plain data (inline tables and arrays; strings as JSON-escaped basic strings)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"no TOML for {type(value).__name__}")


def write_toml(path: Path, data: dict[str, Any]) -> Path:
    path.write_text("".join(f"{key} = {toml_value(value)}\n" for key, value in data.items()))
    return path


def emulator_cell(seed: int = 4, repeats: int = 2, settle_delay: float = 0.01) -> dict[str, Any]:
    return {"robot": {"driver": "abb-s3", "port": "${emulator:abb-s3}"},
            "instruments": [{"driver": "romer", "port": "${emulator:romer}"}],
            "model": {"robot": "irb2000"}, "markers": {"tcp": [0.0, 0.0, 0.05]},
            "safety": {"joint_limits_deg": {"2": [-40.0, 40.0], "3": [-50.0, 50.0]}},
            "measure": {"repeats": repeats, "settle_delay": settle_delay},
            # idealised: the world restarts with the killed daemon; the realistic preset's motion history
            # (thermal warm-up, backlash) would make the re-measured pose differ from an uninterrupted run's.
            "sim": {"preset": "motta", "seed": seed, "idealised": True, "emulators": {"abb-s3": {}, "romer": {}}}}


@dataclass
class Kill:
    measured_before: int
    """Poses the daemon had reported measured just before it was killed."""
    journalled_after: int
    """Measured poses in the journal after the kill (never fewer: nothing acknowledged is lost)."""
    restart_seconds: float
    """From the restart to the daemon answering again."""


@dataclass
class KillRun:
    observations: dict[str, str]
    kills: list[Kill] = field(default_factory=list)
    pauses: list[str] = field(default_factory=list)
    """The reason of every pause the campaign went through (each was resumed)."""
    moves: Path | None = None
    log: Path | None = None
    campaign: str = ""
    total: int = 0
    final: CampaignInfo | None = None
    poses: list[PoseInfo] = field(default_factory=list)
    seconds: float = 0.0


class Daemon:
    """A daemon subprocess on its own endpoint and state directory."""

    def __init__(self, workdir: Path, name: str, cell: dict[str, Any], faults: str = "") -> None:
        self.endpoint = free_endpoint()
        self.state = workdir / f"{name}-state"
        self.moves = workdir / f"{name}-moves.jsonl"
        self.config = write_toml(workdir / f"{name}.toml", {
            "service": {"state_dir": str(self.state), "zenoh": {"listen": [self.endpoint]}},
            "cells": {CELL: cell}})
        self.faults = faults
        self.log = workdir / f"{name}.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def spawn(self) -> None:
        cmd = [sys.executable, "-m", "calsvc.faults.serve", "--config", str(self.config), "--moves", str(self.moves),
               "--log-level", "INFO"]
        if self.faults:
            cmd += ["--faults", self.faults]
        with self.log.open("ab") as log:  # the child keeps its own copy of the descriptor
            self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log,
                                         env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        code = self.proc.wait(15)
        if code != -signal.SIGKILL:
            raise RuntimeError(f"daemon exited {code} before the kill: {self._stderr()}")

    def terminate(self) -> int:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(30)

    def _stderr(self) -> str:
        return self.log.read_text(errors="replace")[-2000:] if self.log.exists() else ""

    def cleanup(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def wait_alive(self, session: Any, timeout: float = 30.0) -> float:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"daemon exited {self.proc.returncode}: {self._stderr()}")
            try:
                if call(session, keys.key(CELL, keys.STATUS), None, CellState, timeout=0.1).state != "fault":
                    return time.monotonic() - t0
            except RpcError:
                time.sleep(0.05)
        raise RuntimeError("the daemon did not come up")


def client(endpoint: str) -> Any:
    import zenoh

    # Reconnect quickly after a kill (zenoh's default backoff is about a second and growing).
    retry = {"connect/retry": {"period_init_ms": 20, "period_max_ms": 50, "period_increase_factor": 1.0}}
    return zenoh.open(ZenohConfig(listen=[], connect=[endpoint], overrides=retry).to_zenoh())


def campaign_status(session: Any, cid: str, patience: float = 10.0) -> CampaignInfo:
    """The campaign's status; a daemon that is busy starting up is asked again for ``patience`` s."""
    deadline = time.monotonic() + patience
    while True:
        try:
            return call(session, keys.key(CELL, keys.CAMPAIGN_STATUS), CampaignRef(campaign=cid), CampaignInfo,
                        timeout=2.0)
        except RpcError as exc:
            if exc.code != "no_reply" or time.monotonic() > deadline:
                raise


def _wait(session: Any, cid: str, run: KillRun, until: Any, resume_after: float, timeout: float = 120.0) -> CampaignInfo:
    """Poll the campaign until ``until(info)``; a campaign paused by a fault is resumed (the operator)."""
    deadline = time.monotonic() + timeout
    while True:
        info = campaign_status(session, cid)
        if until(info):
            return info
        if info.status == "paused":
            run.pauses.append(info.reason)
            time.sleep(resume_after)
            try:
                call(session, keys.key(CELL, keys.CAMPAIGN_RESUME), CampaignRef(campaign=cid), CampaignInfo, timeout=5)
            except RpcError as exc:  # it may have been resumed already (a restart, another client)
                run.pauses.append(f"resume refused: {exc}")
            continue
        if time.monotonic() > deadline:
            raise RuntimeError(f"campaign stuck at {info.measured} measured ({info.status}: {info.reason})")
        time.sleep(0.002)


def run_campaign(workdir: Path, name: str, kills: int = 0, seed: int = 0, poses: int = 60,
                 validation: int = 15, cell: dict[str, Any] | None = None, faults: str = "",
                 request: CampaignStart | None = None, resume_after: float = 0.2) -> KillRun:
    """One campaign, killed ``kills`` times at random moments; its observation CSVs at the end.

    ``faults`` is passed to the daemon (``--faults``); a campaign that pauses on a device fault is
    resumed after ``resume_after`` seconds, as an operator would once the fault is cleared.
    """
    rng = np.random.default_rng(seed)
    started = time.perf_counter()
    daemon = Daemon(workdir, name, cell or emulator_cell(), faults)
    daemon.spawn()
    session = client(daemon.endpoint)
    run = KillRun(observations={}, moves=daemon.moves)
    try:
        daemon.wait_alive(session)
        request = request or CampaignStart(
            calibration=[RandomPlan(count=poses, seed=2)],
            validation=[RandomPlan(count=validation, seed=3)] if validation else [], seed=11, identify=False)
        info = call(session, keys.key(CELL, keys.CAMPAIGN_START), request, CampaignInfo, timeout=60)
        run.total = info.total
        run.campaign = info.id
        # Spread the kills over the campaign: each waits for a random share of what is left.
        for k in range(kills):
            seen = campaign_status(session, info.id)
            left = info.total - seen.measured - seen.skipped
            target = seen.measured + seen.skipped + int(rng.integers(1, max(2, left // (kills - k + 1))))
            now = _wait(session, info.id, run, lambda i, t=target: i.measured + i.skipped >= t
                        or i.status not in ("running", "paused"), resume_after)
            if now.status != "running":
                raise RuntimeError(f"campaign ended ({now.status}) before kill {k + 1} of {kills}")
            time.sleep(float(rng.uniform(0, 0.01)))  # somewhere inside the next pose
            daemon.kill()
            journal = Journal(daemon.state / "journal.sqlite")
            journalled = journal.counts(info.id).get("measured", 0)
            journal.close()
            daemon.spawn()
            run.kills.append(Kill(now.measured, journalled, daemon.wait_alive(session)))
        final = _wait(session, info.id, run, lambda i: i.status in ("done", "failed", "aborted"), resume_after,
                      timeout=300)
        if final.status != "done" or final.pending:
            raise RuntimeError(f"campaign ended {final.status}: {final.reason}")
        run.final = final
        res = call(session, keys.key(CELL, keys.CAMPAIGN_RESULTS),
                   ResultsRequest(campaign=info.id, observations=True), CampaignResults, timeout=30)
        run.observations = res.observations or {}
        run.poses = res.poses
        code = daemon.terminate()
        if code != 0:
            raise RuntimeError(f"daemon exited {code} on SIGTERM: {daemon._stderr()}")
    finally:
        session.close()
        daemon.cleanup()
    run.log = daemon.log
    run.seconds = time.perf_counter() - started
    return run
