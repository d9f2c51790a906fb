"""A threaded TCP server for emulators: accept in one daemon thread, serve each client in another.

The emulator supplies ``handler(connection)``, which runs until the client leaves or the server
stops; :class:`Connection` turns socket errors into "the peer is gone" (``recv`` returns ``b""``,
``send`` returns False), so a handler is a plain loop. ``start()`` returns ``host:port`` — with
port 0 the kernel picks a free one, which is what tests use.
"""

from __future__ import annotations

import contextlib
import select
import socket
import struct
import threading
from collections.abc import Callable

ACCEPT_POLL = 0.05
"""Seconds between checks for stop() in the accept loop (stop() returns within about this)."""


class Connection:
    """One client of a :class:`TcpServer`."""

    def __init__(self, sock: socket.socket, peer: tuple[str, int], number: int) -> None:
        self.sock, self.peer, self.number = sock, peer, number
        self.closed = False
        self._send_lock = threading.Lock()

    def recv(self, size: int = 65536, timeout: float | None = None) -> bytes:
        """Bytes from the client; ``b""`` once it closed or the connection broke; TimeoutError after
        ``timeout`` seconds without bytes (None: wait)."""
        if self.closed:
            return b""
        try:
            if timeout is not None:
                ready, _, _ = select.select([self.sock], [], [], max(timeout, 0.0))
                if not ready:
                    raise TimeoutError
            return self.sock.recv(size)
        except (OSError, ValueError) as exc:
            if isinstance(exc, TimeoutError):
                raise
            self.closed = True
            return b""

    def send(self, data: bytes) -> bool:
        """Send all of ``data`` (thread-safe); False when the client is gone."""
        if self.closed:
            return False
        with self._send_lock:
            try:
                self.sock.sendall(data)
                return True
            except (OSError, ValueError):
                self.closed = True
                return False

    def close(self) -> None:
        """An orderly close (FIN)."""
        self.closed = True
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            self.sock.close()

    def abort(self) -> None:
        """A reset (RST), as a crashing or rebooting device does."""
        self.closed = True
        with contextlib.suppress(OSError):
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        self.close()


class TcpServer:
    """Listens on ``host:port``; each accepted client is served by ``handler`` in a daemon thread.

    ``admit()``, when given, is asked on every accept: False closes the new connection at once (a
    device still booting). ``accepted`` counts the connections served.
    """

    def __init__(self, handler: Callable[[Connection], None], host: str = "127.0.0.1", port: int = 0, *,
                 name: str = "emulator", backlog: int = 8, admit: Callable[[], bool] | None = None) -> None:
        self.handler, self.host, self.port, self.name = handler, host, int(port), name
        self.backlog, self.admit = backlog, admit
        self.accepted = 0
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._clients: dict[int, Connection] = {}

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def connections(self) -> list[Connection]:
        with self._lock:
            return list(self._clients.values())

    def bind(self) -> str:
        """Bind and listen without serving yet (so several ports can be claimed all or nothing)."""
        if self._sock is None:
            family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
            sock = socket.socket(family, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind((self.host, self.port))
                sock.listen(self.backlog)
            except OSError:
                sock.close()
                raise
            self.port = int(sock.getsockname()[1])
            self._sock = sock
        return self.address

    def start(self) -> str:
        """Start accepting in a daemon thread; returns ``host:port``."""
        address = self.bind()
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._accept, name=f"{self.name}-accept", daemon=True)
            self._thread.start()
        return address

    def stop(self) -> None:
        """Stop accepting and close every connection; returns once the accept thread ended."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=2.0)
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None
        self.reset_connections(abort=False)

    def reset_connections(self, abort: bool = True) -> None:
        """Drop every open connection (a reset by default: like a device or proxy restarting)."""
        with self._lock:
            clients, self._clients = list(self._clients.values()), {}
        for conn in clients:
            conn.abort() if abort else conn.close()

    def _accept(self) -> None:
        while not self._stop.is_set():
            sock = self._sock
            if sock is None:
                return
            try:
                ready, _, _ = select.select([sock], [], [], ACCEPT_POLL)
                if not ready:
                    continue
                client, peer = sock.accept()
            except (OSError, ValueError):
                return
            if self._stop.is_set() or (self.admit is not None and not self.admit()):
                client.close()
                continue
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self.accepted += 1
                conn = Connection(client, peer[:2], self.accepted)
                self._clients[conn.number] = conn
            threading.Thread(target=self._serve, args=(conn,), name=f"{self.name}-client-{conn.number}",
                             daemon=True).start()

    def _serve(self, conn: Connection) -> None:
        try:
            self.handler(conn)
        except (OSError, ValueError):  # the peer went away, or stop() closed the socket under it
            pass
        finally:
            with self._lock:
                self._clients.pop(conn.number, None)
            conn.close()
