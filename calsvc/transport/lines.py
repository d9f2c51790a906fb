"""A line-protocol TCP emulator base: subclass, name it, answer lines.

::

    class GaugeEmulator(LineEmulator):
        name = "gauge"
        default_cell = "irb120"          # the preset `calsvc emulate gauge` starts with
        default_port = 5025

        def reply(self, line: str) -> str | None:
            ...                          # one answer line (without the terminator), or None

Every client gets its own thread; :meth:`reply` may therefore run in several threads at once
(the World is thread-safe; guard your own state with ``self.lock``). The fault knobs of
:class:`~calsvc.transport.faults.FaultKnobs` apply to every answer; ``stats`` counts
``connections``, ``requests``, ``bad_lines`` and what the knobs did.
"""

from __future__ import annotations

import threading
from typing import Any, ClassVar

from calsvc_protocols.errors import ProtocolError as CodecError

from calsvc.transport.client import LineDecoder
from calsvc.transport.faults import FaultKnobs
from calsvc.transport.server import Connection, TcpServer


class LineEmulator(FaultKnobs):
    name: ClassVar[str] = "line-emulator"
    default_cell: ClassVar[str | None] = None
    """The ``calsvc.sim.cells`` preset ``calsvc emulate NAME`` builds the world from (None: motta)."""
    default_port: ClassVar[int] = 0
    terminator: ClassVar[bytes] = b"\n"
    encoding: ClassVar[str] = "ascii"
    max_line: ClassVar[int] = 4096

    def __init__(self, world: Any, host: str = "127.0.0.1", port: int | None = None, *, corrupt_rate: float = 0.0,
                 drop_rate: float = 0.0, silent: bool = False, delay: float = 0.0, seed: int | None = None) -> None:
        self.world = world
        self.init_faults(corrupt_rate=corrupt_rate, drop_rate=drop_rate, silent=silent, delay=delay, seed=seed)
        self.lock = threading.RLock()
        self.server = TcpServer(self._serve, host, self.default_port if port is None else int(port), name=self.name)

    # --- what a subclass writes ---------------------------------------------------------------
    def greeting(self) -> str | None:
        """A line sent to every new client before anything else (None: none)."""
        return None

    def reply(self, line: str) -> str | None:
        """The answer to one request line (without the terminator), or None for no answer."""
        raise NotImplementedError

    def bad_line(self, error: CodecError) -> str | None:
        """The answer to a line that is too long or not in ``encoding`` (default: none)."""
        return None

    def closes_after(self, line: str, answer: str | None) -> bool:
        """True to close the connection after this answer (a ``quit`` command)."""
        return False

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> str:
        return self.server.start()

    def stop(self) -> None:
        self.server.stop()

    def reset_connections(self) -> None:
        """Reset every open connection, as a rebooting device does."""
        self.server.reset_connections()

    @property
    def port(self) -> int:
        return self.server.port

    def __enter__(self) -> LineEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- serving ------------------------------------------------------------------------------
    def send_line(self, conn: Connection, text: str) -> bool:
        data = self.faulted(text.encode(self.encoding) + self.terminator)
        return data is None or conn.send(data)

    def _serve(self, conn: Connection) -> None:
        self.stats["connections"] += 1
        lines = LineDecoder(self.terminator, self.encoding, self.max_line)
        hello = self.greeting()
        if hello is not None and not self.send_line(conn, hello):
            return
        while data := conn.recv():
            try:
                received = lines.feed(data)
            except CodecError as exc:
                self.stats["bad_lines"] += 1
                answer = self.bad_line(exc)
                if answer is not None and not self.send_line(conn, answer):
                    return
                continue
            for line in received:
                self.stats["requests"] += 1
                answer = self.reply(line)
                if answer is not None and not self.send_line(conn, answer):
                    return
                if self.closes_after(line, answer):
                    return
