"""The campaign journal: SQLite in WAL mode with synchronous=FULL.

Tables: ``campaigns``, ``poses`` (planned target, status, reason), ``observations`` (one row per
instrument and marker of a measured pose) and ``documents`` (bluesky-like: ``start``, one ``event``
per pose, ``stop``). A pose's observations, its status and its event document are written in ONE
transaction, so after a crash (even kill -9) a pose is either fully recorded or still pending:
resuming at the first pending pose loses nothing and duplicates nothing (primary keys forbid
duplicates as well).
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calsvc.campaign.plans import PlannedPose
from calsvc.core.observations import Observations

SCHEMA = """
CREATE TABLE IF NOT EXISTS campaigns (
    id TEXT PRIMARY KEY, cell TEXT NOT NULL, status TEXT NOT NULL, reason TEXT NOT NULL DEFAULT '',
    seed INTEGER NOT NULL, request TEXT NOT NULL, created REAL NOT NULL, updated REAL NOT NULL,
    result_dir TEXT, summary TEXT
);
CREATE TABLE IF NOT EXISTS poses (
    campaign TEXT NOT NULL REFERENCES campaigns(id), idx INTEGER NOT NULL, pose_set TEXT NOT NULL,
    region TEXT NOT NULL, q TEXT NOT NULL, status TEXT NOT NULL, reason TEXT NOT NULL DEFAULT '',
    attempts INTEGER NOT NULL DEFAULT 0, updated REAL NOT NULL, PRIMARY KEY (campaign, idx)
);
CREATE TABLE IF NOT EXISTS observations (
    campaign TEXT NOT NULL, pose INTEGER NOT NULL, instrument TEXT NOT NULL, marker TEXT NOT NULL,
    q TEXT NOT NULL, x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    qx REAL, qy REAL, qz REAL, qw REAL, sigma REAL NOT NULL, spread REAL NOT NULL,
    repeats INTEGER NOT NULL, time REAL NOT NULL,
    PRIMARY KEY (campaign, pose, instrument, marker),
    FOREIGN KEY (campaign, pose) REFERENCES poses(campaign, idx)
);
CREATE TABLE IF NOT EXISTS documents (
    campaign TEXT NOT NULL, seq INTEGER NOT NULL, kind TEXT NOT NULL, body TEXT NOT NULL, time REAL NOT NULL,
    PRIMARY KEY (campaign, seq)
);
"""

ACTIVE = ("running", "paused", "identifying", "verifying")


@dataclass(frozen=True)
class ObservationRow:
    instrument: str
    marker: str
    q: tuple[float, ...]
    position: tuple[float, float, float]
    sigma: float
    spread: float
    repeats: int
    quaternion: tuple[float, float, float, float] | None = None


@dataclass(frozen=True)
class CampaignRow:
    id: str
    cell: str
    status: str
    reason: str
    seed: int
    request: dict[str, Any]
    created: float
    updated: float
    result_dir: str | None
    summary: dict[str, Any] | None


@dataclass(frozen=True)
class PoseRow:
    idx: int
    set: str
    region: str
    q: tuple[float, ...]
    status: str
    reason: str
    attempts: int


class Journal:
    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._lock = threading.RLock()
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    # --- campaigns ------------------------------------------------------------------------------
    def create(self, cid: str, cell: str, seed: int, request: dict[str, Any], poses: Sequence[PlannedPose],
               start_doc: dict[str, Any]) -> None:
        now = time.time()
        with self._tx() as db:
            db.execute("INSERT INTO campaigns VALUES (?,?,?,?,?,?,?,?,NULL,NULL)",
                       (cid, cell, "running", "", seed, json.dumps(request), now, now))
            db.executemany(
                "INSERT INTO poses VALUES (?,?,?,?,?,?,?,0,?)",
                [(cid, i, p.set, p.region, json.dumps(list(p.q)), "pending", p.reason or "", now)
                 for i, p in enumerate(poses)])
            self._doc(db, cid, "start", start_doc)

    def set_status(self, cid: str, status: str, reason: str = "", doc: tuple[str, dict[str, Any]] | None = None,
                   result_dir: str | None = None, summary: dict[str, Any] | None = None) -> None:
        with self._tx() as db:
            db.execute("UPDATE campaigns SET status=?, reason=?, updated=? WHERE id=?", (status, reason, time.time(), cid))
            if result_dir is not None:
                db.execute("UPDATE campaigns SET result_dir=?, summary=? WHERE id=?",
                           (result_dir, json.dumps(summary), cid))
            if doc is not None:
                self._doc(db, cid, doc[0], doc[1])

    def campaign(self, cid: str) -> CampaignRow | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM campaigns WHERE id=?", (cid,)).fetchone()
        return _campaign(row) if row else None

    def campaigns(self, cell: str | None = None) -> list[CampaignRow]:
        with self._lock:
            if cell is None:
                rows = self._db.execute("SELECT * FROM campaigns ORDER BY created").fetchall()
            else:
                rows = self._db.execute("SELECT * FROM campaigns WHERE cell=? ORDER BY created", (cell,)).fetchall()
        return [_campaign(r) for r in rows]

    def active(self, cell: str) -> list[CampaignRow]:
        return [c for c in self.campaigns(cell) if c.status in ACTIVE]

    # --- poses ----------------------------------------------------------------------------------
    def poses(self, cid: str, status: str | None = None) -> list[PoseRow]:
        sql = "SELECT idx, pose_set, region, q, status, reason, attempts FROM poses WHERE campaign=?"
        args: tuple[Any, ...] = (cid,)
        if status is not None:
            sql += " AND status=?"
            args += (status,)
        with self._lock:
            rows = self._db.execute(sql + " ORDER BY idx", args).fetchall()
        return [PoseRow(r[0], r[1], r[2], tuple(json.loads(r[3])), r[4], r[5], r[6]) for r in rows]

    def counts(self, cid: str) -> dict[str, int]:
        with self._lock:
            rows = self._db.execute("SELECT status, COUNT(*) FROM poses WHERE campaign=? GROUP BY status",
                                    (cid,)).fetchall()
        return {r[0]: int(r[1]) for r in rows}

    def record_pose(self, cid: str, idx: int, observations: Sequence[ObservationRow], event: dict[str, Any],
                    attempts: int) -> None:
        """The pose's observations, its 'measured' status and its event: one transaction."""
        now = time.time()
        with self._tx() as db:
            db.executemany(
                "INSERT INTO observations VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                [(cid, idx, o.instrument, o.marker, json.dumps(list(o.q)), *o.position,
                  *(o.quaternion if o.quaternion is not None else (None,) * 4), o.sigma, o.spread, o.repeats, now)
                 for o in observations])
            cur = db.execute("UPDATE poses SET status='measured', reason='', attempts=?, updated=? "
                             "WHERE campaign=? AND idx=? AND status='pending'", (attempts, now, cid, idx))
            if cur.rowcount != 1:
                raise RuntimeError(f"pose {idx} of campaign {cid} is not pending")
            self._doc(db, cid, "event", event)

    def update_targets(self, cid: str, targets: dict[int, tuple[float, ...]], event: dict[str, Any]) -> None:
        """New joint targets for pending poses (compensated verification moves) and their document: one transaction."""
        now = time.time()
        with self._tx() as db:
            for idx, q in targets.items():
                cur = db.execute("UPDATE poses SET q=?, updated=? WHERE campaign=? AND idx=? AND status='pending'",
                                 (json.dumps([float(v) for v in q]), now, cid, idx))
                if cur.rowcount != 1:
                    raise RuntimeError(f"pose {idx} of campaign {cid} is not pending")
            self._doc(db, cid, "event", event)

    def skip_pose(self, cid: str, idx: int, reason: str, event: dict[str, Any], attempts: int) -> None:
        with self._tx() as db:
            db.execute("UPDATE poses SET status='skipped', reason=?, attempts=?, updated=? "
                       "WHERE campaign=? AND idx=? AND status='pending'", (reason, attempts, time.time(), cid, idx))
            self._doc(db, cid, "event", event)

    # --- observations ---------------------------------------------------------------------------
    def observations(self, cid: str, pose_set: str, instrument: str | None = None) -> Observations | None:
        sql = ("SELECT o.pose, o.q, o.marker, o.x, o.y, o.z, o.qx, o.qy, o.qz, o.qw, o.sigma, o.instrument "
               "FROM observations o JOIN poses p ON p.campaign=o.campaign AND p.idx=o.pose "
               "WHERE o.campaign=? AND p.pose_set=?")
        args: tuple[Any, ...] = (cid, pose_set)
        if instrument is not None:
            sql += " AND o.instrument=?"
            args += (instrument,)
        with self._lock:
            rows = self._db.execute(sql + " ORDER BY o.pose, o.marker", args).fetchall()
        if not rows:
            return None
        full = all(r[6] is not None for r in rows)
        return Observations(
            pose=np.array([r[0] for r in rows]), q=np.array([json.loads(r[1]) for r in rows]),
            marker=tuple(r[2] for r in rows), position=np.array([r[3:6] for r in rows], dtype=float),
            quaternion=np.array([r[6:10] for r in rows], dtype=float) if full else None,
            sigma=np.array([r[10] for r in rows], dtype=float),
        )

    def instruments(self, cid: str) -> list[str]:
        with self._lock:
            rows = self._db.execute("SELECT DISTINCT instrument FROM observations WHERE campaign=? ORDER BY instrument",
                                    (cid,)).fetchall()
        return [r[0] for r in rows]

    # --- documents ------------------------------------------------------------------------------
    def _doc(self, db: sqlite3.Connection, cid: str, kind: str, body: dict[str, Any]) -> int:
        seq = int(db.execute("SELECT COALESCE(MAX(seq), -1) + 1 FROM documents WHERE campaign=?",
                             (cid,)).fetchone()[0])
        db.execute("INSERT INTO documents VALUES (?,?,?,?,?)", (cid, seq, kind, json.dumps(body), time.time()))
        return seq

    def documents(self, cid: str, kind: str | None = None) -> list[tuple[int, str, dict[str, Any]]]:
        sql = "SELECT seq, kind, body FROM documents WHERE campaign=?"
        args: tuple[Any, ...] = (cid,)
        if kind is not None:
            sql += " AND kind=?"
            args += (kind,)
        with self._lock:
            rows = self._db.execute(sql + " ORDER BY seq", args).fetchall()
        return [(int(r[0]), r[1], json.loads(r[2])) for r in rows]


def _campaign(r: tuple[Any, ...]) -> CampaignRow:
    return CampaignRow(r[0], r[1], r[2], r[3], int(r[4]), json.loads(r[5]), float(r[6]), float(r[7]), r[8],
                       json.loads(r[9]) if r[9] else None)


def export(journal: Journal, cid: str, out_dir: Path | str, instrument: str | None = None) -> dict[str, Path]:
    """Write ``<cid>-calibration.csv`` and ``<cid>-validation.csv`` (the observation CSV contract)."""
    from calsvc.io.observations import write_csv

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if instrument is None:
        names = journal.instruments(cid)
        instrument = names[0] if names else None
    written: dict[str, Path] = {}
    for pose_set in ("calibration", "validation"):
        obs = journal.observations(cid, pose_set, instrument)
        if obs is not None:
            path = out / f"{cid}-{pose_set}.csv"
            write_csv(path, obs)
            written[pose_set] = path
    return written
