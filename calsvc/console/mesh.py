"""The console's zenoh side: its sessions (one per role, or one shared), live subscriptions, requests.

Roles map onto the site router's ACL (docs/deployment.md): reads and the live subscriptions use the
``viewer`` session, campaign control the ``operator`` session. Without per-role configurations a
single session serves both. The e-stop is everyone's: it goes out on the operator session when there
is one (a viewer's credentials may not carry ``estop`` through the router's ACL).

Every blocking zenoh call runs in a worker thread; subscription callbacks only hand samples to the
:class:`~calsvc.console.hub.Hub` and return.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
from typing import Any, TypeVar

import anyio.to_thread
from pydantic import BaseModel

from calsvc.bus import keys
from calsvc.bus.rpc import call
from calsvc.console.hub import Event, Hub

log = logging.getLogger("calsvc.console")
Rep = TypeVar("Rep", bound=BaseModel)

LIVE = {keys.STATE: "state", keys.PROGRESS: "progress", keys.DOCUMENTS: "document"}


class Mesh:
    def __init__(self, configs: dict[str, Any], hub: Hub, timeout: float = 10.0) -> None:
        """``configs``: role ("default", "operator", "viewer") -> zenoh.Config; at least one."""
        import zenoh

        self.hub, self.timeout = hub, timeout
        self.sessions: dict[str, Any] = {}
        try:
            for role, conf in configs.items():
                self.sessions[role] = zenoh.open(conf)
        except Exception:
            self.close()
            raise
        self._declared: list[Any] = []
        self._lock = threading.Lock()
        self.alive: dict[str, set[str]] = {}  # cell -> device tokens seen
        self._live = False  # the liveliness subscriber of start_live() keeps `alive` current

    def session(self, purpose: str) -> Any:
        """The session for ``purpose``: read, control or estop."""
        order = {"read": ("viewer", "default", "operator"), "control": ("operator", "default", "viewer"),
                 "estop": ("operator", "default", "viewer")}[purpose]
        for role in order:
            if role in self.sessions:
                return self.sessions[role]
        raise RuntimeError("no zenoh session")

    # --- live -----------------------------------------------------------------------------------
    def start_live(self) -> None:
        session = self.session("read")
        for suffix, kind in LIVE.items():
            def on_sample(sample: Any, kind: str = kind) -> None:
                try:
                    cell = str(sample.key_expr).split("/")[1]  # calsvc/<cell>/...
                    self.hub.publish_threadsafe(Event(cell, kind, sample.payload.to_bytes().decode()))
                except Exception:  # a bad sample is dropped, never raised into zenoh
                    log.debug("dropped a sample on %s", sample.key_expr)
            # calsvc/*/<suffix>: the keys the router's ACL grants viewers (not calsvc/**).
            self._declared.append(session.declare_subscriber(keys.key("*", suffix), on_sample))

        def on_token(sample: Any) -> None:
            cell, device = keys.cell_of_token(str(sample.key_expr))
            alive = str(sample.kind).upper().endswith("PUT")
            with self._lock:
                if device is None and not alive:
                    self.alive.pop(cell, None)
                elif alive:
                    self.alive.setdefault(cell, set()).update([device] if device else [])
                elif cell in self.alive:
                    self.alive[cell].discard(device)
            self.hub.publish_threadsafe(Event(cell, "alive", json.dumps(
                {"cell": cell, "device": device, "alive": alive})))

        self._declared.append(session.liveliness().declare_subscriber(f"@{keys.ROOT}/**", on_token, history=True))
        self._live = True

    def cells_alive(self) -> dict[str, set[str]]:
        """Cells (and device tokens) alive now, asked from the mesh (blocking).

        The router answers from its token table and ends the query with its final reply (about a
        millisecond on loopback), so the timeout only bounds a slow mesh; it is the console's request
        timeout, not a short fixed one: on a loaded router a one-second limit cut the answer off and
        the console listed no cells at all (and an e-stop of "every cell alive" reached none).

        The router can also end the query at once with no token at all while the cells' tokens stand
        (seen on a loaded machine, about one query in ten with two busy loops beside the mesh; the
        next query lists them again). Once :meth:`start_live` runs, its liveliness subscriber keeps
        ``alive`` current from the tokens' own puts and deletes, so the answer is the query's tokens
        together with those: a lost answer no longer hides a live cell from the list or the e-stop.
        """
        found: dict[str, set[str]] = {}
        for reply in self.session("read").liveliness().get(f"@{keys.ROOT}/**", timeout=self.timeout):
            if reply.ok is not None:
                cell, device = keys.cell_of_token(str(reply.ok.key_expr))
                found.setdefault(cell, set()).update([device] if device else [])
        with self._lock:
            if self._live:  # the subscriber alone owns `alive` then: a query never brings back a deleted token
                for cell, devices in self.alive.items():
                    found.setdefault(cell, set()).update(devices)
            else:
                self.alive = {c: set(d) for c, d in found.items()}
        return found

    # --- requests -------------------------------------------------------------------------------
    async def call(self, purpose: str, cell: str, suffix: str, request: BaseModel | None, reply: type[Rep],
                   timeout: float | None = None) -> Rep:
        """A request to a cell's queryable, in a worker thread; RpcError as from calsvc.bus.rpc.call."""
        keys.check_name(cell)
        session = self.session(purpose)
        result: Rep = await anyio.to_thread.run_sync(
            lambda: call(session, keys.key(cell, suffix), request, reply, timeout or self.timeout))
        return result

    async def alive_cells(self) -> dict[str, set[str]]:
        found: dict[str, set[str]] = await anyio.to_thread.run_sync(self.cells_alive)
        return found

    def close(self) -> None:
        for d in getattr(self, "_declared", []):
            with contextlib.suppress(Exception):  # closing anyway
                d.undeclare()
        self._declared = []
        for s in self.sessions.values():
            with contextlib.suppress(Exception):
                s.close()
        self.sessions = {}
