"""A serial line for emulators: a pty pair, the device on the master side, a driver on the slave path.

``start()`` returns the slave's path (``/dev/pts/N``); a driver opens it with pyserial exactly like
a real port. Both sides are raw (no echo, no CR/LF translation, no signals), and the master is
non-blocking: when the line's buffer is full a write is lost, like a UART overrun. The serving
thread waits for input at most ``wait`` seconds, then calls ``step(data)`` — ``data`` is ``b""``
when nothing came — so the emulator can also do timed work (streaming, retransmissions); ``step``
returns the next wait (None: the default ``poll``).
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from collections.abc import Callable


class PtyServer:
    def __init__(self, step: Callable[[bytes], float | None], *, name: str = "emulator", poll: float = 0.05) -> None:
        self.step, self.name, self.poll = step, name, poll
        self.path = ""
        self._fds: tuple[int, int] | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()

    def start(self) -> str:
        if self._thread is not None:
            return self.path
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._fds = (master, slave)  # holding the slave open keeps the master readable between clients
        self.path = os.ttyname(slave)
        self._stopping.clear()
        self._thread = threading.Thread(target=self._serve, name=f"{self.name} {self.path}", daemon=True)
        self._thread.start()
        return self.path

    def stop(self) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._fds is not None:
            for fd in self._fds:
                os.close(fd)
            self._fds = None

    def write(self, data: bytes) -> bool:
        """Put ``data`` on the line; False when it was lost (buffer full, or not started)."""
        if self._fds is None:
            return False
        try:
            return os.write(self._fds[0], data) == len(data)
        except OSError:  # BlockingIOError included: an overrun
            return False

    def _serve(self) -> None:
        assert self._fds is not None
        master = self._fds[0]
        wait = self.poll
        while not self._stopping.is_set():
            data = b""
            ready, _, _ = select.select([master], [], [], max(wait, 0.0))
            if ready:
                try:
                    data = os.read(master, 4096)
                except (BlockingIOError, InterruptedError):
                    pass
                except OSError:  # EIO while no client holds the line
                    time.sleep(0.01)
            next_wait = self.step(data)
            wait = self.poll if next_wait is None else next_wait
