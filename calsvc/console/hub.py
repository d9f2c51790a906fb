"""Fan-out of the mesh's live publications to the browsers' event streams.

Zenoh delivers samples on its own threads; :meth:`Hub.publish_threadsafe` only schedules the
sample onto the event loop (it never waits), so the daemon and zenoh are never held up by a
browser. Each browser stream has a bounded queue: a client that falls :data:`QUEUE` events behind
is dropped (its stream ends; the browser's EventSource reconnects and reloads a fresh snapshot).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from dataclasses import dataclass, field
from typing import Any

QUEUE = 256
HISTORY = 4000  # progress points kept per campaign; beyond, every other one is dropped (the whole curve stays)
CAMPAIGNS = 10  # campaigns whose progress history is kept


def point(progress: dict[str, Any]) -> dict[str, Any]:
    """What the live chart needs of one Progress message."""
    return {k: progress.get(k) for k in ("done", "total", "pose", "status", "live_error", "after")}


@dataclass(frozen=True)
class Event:
    cell: str
    kind: str  # state | progress | document | alive
    data: str  # JSON text, passed through as the daemon published it


DROPPED = Event("", "dropped", "{}")


@dataclass(eq=False)
class Subscriber:
    cell: str | None  # None: every cell
    queue: asyncio.Queue[Event] = field(default_factory=lambda: asyncio.Queue(maxsize=QUEUE))
    dropped: bool = False


class Hub:
    def __init__(self) -> None:
        self.loop: asyncio.AbstractEventLoop | None = None
        self.subscribers: set[Subscriber] = set()
        self.states: dict[str, str] = {}  # cell -> latest CellState JSON
        self.progress: dict[str, str] = {}  # campaign -> latest Progress JSON
        self.history: dict[str, list[dict[str, Any]]] = {}  # campaign -> compact points, for late pages
        self.dropped = 0
        self.delivered = 0

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop

    def publish_threadsafe(self, event: Event) -> None:
        """From any thread; returns at once (events before the loop is bound are dropped)."""
        loop = self.loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
            loop.call_soon_threadsafe(self.publish, event)

    def publish(self, event: Event) -> None:
        if event.kind == "state":
            self.states[event.cell] = event.data
        elif event.kind == "progress":
            try:
                body = json.loads(event.data)
                campaign = body["campaign"]
            except (ValueError, KeyError, TypeError):
                return
            if not isinstance(campaign, str):
                return
            self.progress[campaign] = event.data
            points = self.history.setdefault(campaign, [])
            if len(points) >= HISTORY:
                points[:] = points[::2]
            points.append(point(body))
            while len(self.history) > CAMPAIGNS:  # the newest campaigns only
                oldest = next(iter(self.history))
                self.history.pop(oldest)
                self.progress.pop(oldest, None)
        for sub in list(self.subscribers):
            if sub.dropped or (sub.cell is not None and sub.cell != event.cell):
                continue
            try:
                sub.queue.put_nowait(event)
                self.delivered += 1
            except asyncio.QueueFull:
                self.drop(sub)

    def drop(self, sub: Subscriber) -> None:
        sub.dropped = True
        self.dropped += 1
        while not sub.queue.empty():
            sub.queue.get_nowait()
        sub.queue.put_nowait(DROPPED)

    def subscribe(self, cell: str | None) -> Subscriber:
        sub = Subscriber(cell)
        self.subscribers.add(sub)
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        self.subscribers.discard(sub)

    def stats(self) -> dict[str, Any]:
        return {"clients": len(self.subscribers), "delivered": self.delivered, "dropped": self.dropped}
