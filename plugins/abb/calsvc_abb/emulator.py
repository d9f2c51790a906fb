"""The ``abb-s3`` emulator: an S3 controller serving ADLP-10/ARAP on the master side of a pty."""

from __future__ import annotations

import time
from typing import ClassVar

import numpy as np
from calsvc_protocols import adlp10

from calsvc.sim.world import World
from calsvc.transport import PtyServer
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
        self.line = PtyServer(self._step, name="abb-s3 emulator", poll=0.01)

    @property
    def path(self) -> str:
        return self.line.path

    @property
    def fault(self) -> int:
        return self.controller.fault

    @fault.setter
    def fault(self, code: int) -> None:
        self.controller.fault = code

    def start(self) -> str:
        return self.line.start()

    def stop(self) -> None:
        self.line.stop()

    def __enter__(self) -> S3Emulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- the serving thread -------------------------------------------------------------------
    def _step(self, data: bytes) -> None:
        if self.silent:
            self._held.clear()
            self.link.frames_to_send()
            return
        events = self.link.receive_data(data, time.monotonic())
        self._transmit(time.monotonic())  # the link ACKs before the controller works
        for event in events:
            if isinstance(event, adlp10.Received):
                self.requests += 1
                self.link.send(self.controller.handle(event.payload), time.monotonic())
        self._transmit(time.monotonic())

    def _transmit(self, now: float) -> None:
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
            self.line.write(frame)

    def _corrupt(self, frame: bytes) -> bytes:
        damaged = bytearray(frame)
        i = int(self._rng.integers(len(damaged)))
        damaged[i] ^= int(self._rng.integers(1, 256))
        return bytes(damaged)
