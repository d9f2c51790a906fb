"""The ``abb-s3`` emulator: an S3 controller serving ADLP-10/ARAP on the master side of a pty."""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from typing import ClassVar

import numpy as np
from calsvc_protocols import adlp10

from calsvc.sim.world import World
from calsvc_abb.controller import Controller


class S3Emulator:
    """Serves one emulated S3 controller on a pty; ``start()`` returns the slave path to open.

    Fault knobs (plain attributes, changeable while running):
    ``corrupt_rate`` probability that an outgoing frame gets one byte flipped;
    ``drop_rate`` probability that an outgoing frame is not sent;
    ``silent`` read and discard everything, answer nothing;
    ``delay`` seconds every outgoing frame is held back;
    ``fault`` a non-zero controller fault code: status FAULT, moves refused.
    Counters: ``requests`` telegrams executed, ``dropped`` and ``corrupted`` frames.
    """

    name: ClassVar[str] = "abb-s3"
    default_cell: ClassVar[str] = "motta"

    def __init__(
        self,
        world: World,
        *,
        corrupt_rate: float = 0.0,
        drop_rate: float = 0.0,
        silent: bool = False,
        delay: float = 0.0,
        fault: int = 0,
        ack_timeout: float = 0.3,
        retries: int = 3,
        seed: int = 0,
        model: str = "",
    ) -> None:
        self.world = world
        self.corrupt_rate = corrupt_rate
        self.drop_rate = drop_rate
        self.silent = silent
        self.delay = delay
        self.controller = Controller(world, model)
        self.controller.fault = fault
        self.link = adlp10.Link(ack_timeout, retries)
        self.requests = 0
        self.dropped = 0
        self.corrupted = 0
        self._rng = np.random.default_rng(seed)
        self._held: list[tuple[float, bytes]] = []
        self._master: int | None = None
        self._slave: int | None = None
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self.path = ""

    @property
    def fault(self) -> int:
        return self.controller.fault

    @fault.setter
    def fault(self, code: int) -> None:
        self.controller.fault = code

    def start(self) -> str:
        if self._thread is not None:
            return self.path
        master, slave = os.openpty()
        # Raw line discipline: no echo, no CR/LF mangling, no signals; bytes pass unchanged.
        tty.setraw(slave)
        tty.setraw(master)
        self._master, self._slave = master, slave
        self.path = os.ttyname(slave)
        self._running.set()
        self._thread = threading.Thread(target=self._serve, name=f"abb-s3 emulator {self.path}", daemon=True)
        self._thread.start()
        return self.path

    def stop(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def __enter__(self) -> S3Emulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- the serving thread -------------------------------------------------------------------
    def _serve(self) -> None:
        master = self._master
        assert master is not None
        while self._running.is_set():
            readable, _, _ = select.select([master], [], [], 0.01)
            data = b""
            if readable:
                try:
                    data = os.read(master, 4096)
                except OSError:  # no process has the slave open right now
                    time.sleep(0.01)
            if self.silent:
                self._held.clear()
                self.link.frames_to_send()
                continue
            events = self.link.receive_data(data, time.monotonic())
            self._transmit(master, time.monotonic())  # the link ACKs before the controller works
            for event in events:
                if isinstance(event, adlp10.Received):
                    self.requests += 1
                    self.link.send(self.controller.handle(event.payload), time.monotonic())
            self._transmit(master, time.monotonic())

    def _transmit(self, master: int, now: float) -> None:
        for frame in self.link.frames_to_send():
            self._held.append((now + self.delay, frame))
        due = [frame for t, frame in self._held if t <= now]
        self._held = [(t, frame) for t, frame in self._held if t > now]
        for frame in due:
            if self._rng.random() < self.drop_rate:
                self.dropped += 1
                continue
            if self._rng.random() < self.corrupt_rate:
                self.corrupted += 1
                frame = self._corrupt(frame)
            os.write(master, frame)

    def _corrupt(self, frame: bytes) -> bytes:
        damaged = bytearray(frame)
        i = int(self._rng.integers(len(damaged)))
        damaged[i] ^= int(self._rng.integers(1, 256))
        return bytes(damaged)
