"""``expected_protocol``: a driver test replays a scripted byte exchange and asserts all of it was used.

The shape is pymeasure's. A script is a list of ``(written, answer)`` pairs: the driver must write
exactly ``written`` next (in any number of writes), after which ``answer`` becomes readable. A
pair with ``written`` None is an unsolicited answer, readable as soon as the script reaches it;
``answer`` None is a device that stays silent. Any other byte written fails the test at once,
naming what was expected; on leaving the ``with`` block, every scripted byte must have been written
and every answer read.

Two fakes stand in for the transport: :class:`ScriptedTransport` (``calsvc.transport.Transport``:
TCP-like ``send``/``recv(timeout)``, the kit's error types) and :class:`ScriptedSerial` (the
pyserial subset a serial driver uses: ``read``/``write``/``in_waiting``/``timeout``). ::

    with expected_protocol(lambda t: Gauge(Gauge.Config(host="x"), connect=lambda: t),
                           [(b"*IDN?\\n", b"ACME,G1,42,1.0\\n"), (b"MEAS?\\n", b"0.5,0.25,1.0\\n")]) as gauge:
        gauge.connect()
        assert gauge.measure()[0].position == (0.0005, 0.00025, 0.001)
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import TypeVar

from calsvc.errors import DeviceTimeout
from calsvc.transport.client import LinkClosed

Exchange = tuple[bytes | None, bytes | None]
D = TypeVar("D")


class ScriptError(AssertionError):
    """The driver wrote something the script does not expect, or left part of it unused."""


class _Script:
    def __init__(self, exchanges: Sequence[Exchange], chunk: int | None) -> None:
        self.exchanges = list(exchanges)
        self.chunk = chunk
        self.written = bytearray()
        self.readable = bytearray()
        self._expect = bytearray()
        self._answer = b""
        self._step = 0
        self._advance()

    def _advance(self) -> None:
        while not self._expect and self.exchanges:
            written, answer = self.exchanges.pop(0)
            self._step += 1
            if written:
                self._expect, self._answer = bytearray(written), answer or b""
            else:
                self.readable += answer or b""

    def write(self, data: bytes) -> None:
        for i, byte in enumerate(data):
            if not self._expect:
                raise ScriptError(f"unexpected write {bytes(data[i:])!r} after the script ended "
                                  f"(wrote so far {bytes(self.written)!r})")
            if byte != self._expect[0]:
                raise ScriptError(f"exchange {self._step}: wrote {bytes(data[i:])!r}, the script expects "
                                  f"{bytes(self._expect)!r} (wrote so far {bytes(self.written)!r})")
            self.written.append(byte)
            del self._expect[0]
            if not self._expect:
                self.readable += self._answer
                self._answer = b""
                self._advance()

    def take(self, size: int) -> bytes:
        n = min(size, len(self.readable), self.chunk or size)
        out = bytes(self.readable[:n])
        del self.readable[:n]
        return out

    def consumed(self) -> bool:
        """Every scripted byte written and every answer read."""
        return not (self._expect or self.exchanges or self.readable)

    def check_consumed(self) -> None:
        if self._expect or self.exchanges:
            left = [(bytes(self._expect), self._answer)] if self._expect else []
            raise ScriptError(f"scripted exchanges never written: {left + self.exchanges}")
        if self.readable:
            raise ScriptError(f"answer bytes never read: {bytes(self.readable)!r}")


class ScriptedTransport(_Script):
    """A TCP-like transport replaying a script. ``recv`` with nothing readable waits (at most 10 ms of
    the timeout, so tests stay fast) and raises DeviceTimeout; with timeout 0 it returns ``b""``.
    ``closes=True``: once the script is used up, the device closes the connection (LinkClosed)."""

    def __init__(self, exchanges: Sequence[Exchange], chunk: int | None = None, closes: bool = False) -> None:
        super().__init__(exchanges, chunk)
        self.closes = closes
        self.closed = self.finished = False
        self.opens = self.closings = 0

    def connector(self) -> Callable[..., ScriptedTransport]:
        """A ``connect()`` that reopens this same script: one script spans the driver's reconnections
        (``opens`` and ``closings`` count them; answers not yet read are lost with the connection)."""

        def connect(*_args: object) -> ScriptedTransport:
            self.opens += 1
            self.closed = False
            return self

        return connect

    def send(self, data: bytes) -> None:
        if self.closed:
            raise LinkClosed("scripted transport: send after close")
        self.write(data)

    def recv(self, timeout: float) -> bytes:
        if self.readable:
            return self.take(65536)
        if self.closes and not self.exchanges and not self._expect:
            raise LinkClosed("scripted transport: the device closed the connection")
        if timeout <= 0:
            return b""
        time.sleep(min(timeout, 0.01))
        raise DeviceTimeout(f"scripted transport: nothing to read within {timeout:.2f} s")

    def finish(self) -> None:
        self.finished = True

    def close(self) -> None:
        if not self.closed:
            self.closings += 1
            self.readable.clear()
        self.closed = True


class ScriptedSerial(_Script):
    """A pyserial-like port replaying a script: ``read`` returns what is readable (``chunk`` bytes at
    most per call) or, like a real port, ``b""`` after ``timeout`` (capped at 10 ms)."""

    def __init__(self, exchanges: Sequence[Exchange], chunk: int | None = None, timeout: float | None = 0.01) -> None:
        super().__init__(exchanges, chunk)
        self.timeout = timeout
        self.closed = False

    @property
    def in_waiting(self) -> int:
        return min(len(self.readable), self.chunk or len(self.readable))

    def read(self, size: int = 1) -> bytes:
        if not self.readable:
            time.sleep(min(self.timeout or 0.0, 0.01))
            return b""
        return self.take(size)

    def write(self, data: bytes) -> int:  # type: ignore[override]
        super().write(bytes(data))
        return len(data)

    def flush(self) -> None:
        pass

    def reset_input_buffer(self) -> None:
        self.readable.clear()

    def close(self) -> None:
        self.closed = True


class Connections:
    """Successive scripted connections, for a driver that reconnects: ``connect()`` hands out the next."""

    def __init__(self, *scripts: ScriptedTransport) -> None:
        self.scripts = list(scripts)
        self.opened = 0

    def __call__(self, *_args: object) -> ScriptedTransport:
        if self.opened >= len(self.scripts):
            raise ScriptError(f"the driver opened connection {self.opened + 1}; the script has {len(self.scripts)}")
        self.opened += 1
        return self.scripts[self.opened - 1]

    def consumed(self) -> bool:
        """Every scripted connection opened and all of each used."""
        return self.opened == len(self.scripts) and all(script.consumed() for script in self.scripts)

    def check_consumed(self) -> None:
        if self.opened < len(self.scripts):
            raise ScriptError(f"only {self.opened} of {len(self.scripts)} scripted connections were opened")
        for script in self.scripts:
            script.check_consumed()


@contextmanager
def expected_protocol(make: Callable[[ScriptedTransport], D], exchanges: Sequence[Exchange], *,
                      chunk: int | None = None, closes: bool = False) -> Iterator[D]:
    """Yield ``make(transport)`` on a :class:`ScriptedTransport`; on exit, every byte must be used."""
    transport = ScriptedTransport(exchanges, chunk=chunk, closes=closes)
    yield make(transport)
    transport.check_consumed()


@contextmanager
def expected_serial(make: Callable[[ScriptedSerial], D], exchanges: Sequence[Exchange], *,
                    chunk: int | None = None) -> Iterator[D]:
    """:func:`expected_protocol` for serial drivers, on a :class:`ScriptedSerial` port."""
    port = ScriptedSerial(exchanges, chunk=chunk)
    yield make(port)
    port.check_consumed()
