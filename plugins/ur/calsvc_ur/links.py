"""The driver's four links to a UR controller, each synchronous and with its own timeout.

- :class:`RTDELink`: handshake, then reads the freshest data package on demand. Reading first drains
  whatever is waiting and then waits for one more package, so a value is never older than the call.
  A stream that stops framing is reconnected (the RTDE stream cannot resynchronise itself).
- :class:`DashboardLink`: one command line, one reply line; reconnects once on a lost connection.
- :func:`send_script`: URScript to the secondary interface (connect, send, close).
- :func:`read_kinematics`: the kinematics-info sub-package from the primary interface.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

from calsvc_protocols.errors import ProtocolError as CodecError
from calsvc_protocols.ur import dashboard
from calsvc_protocols.ur.modes import RobotMode, RuntimeState, SafetyMode
from calsvc_protocols.ur.primary import KinematicsInfo, PrimaryDecoder, RobotState
from calsvc_protocols.ur.rtde import (
    ControllerVersion,
    DataPackage,
    ProtocolVersionReply,
    RTDEClient,
    SetupReply,
    StartReply,
)
from calsvc_protocols.ur.rtde_types import NOT_FOUND

from calsvc.errors import DeviceError, DeviceTimeout, ProtocolError
from calsvc.transport import LineClient, LinkClosed
from calsvc_ur.transport import ConnectionClosed, Connector, Transport

T = TypeVar("T")

#: what the driver subscribes to
RECIPE = (
    "timestamp",
    "actual_q",
    "actual_qd",
    "target_q",
    "actual_TCP_pose",
    "robot_mode",
    "safety_mode",
    "runtime_state",
)


@dataclass(frozen=True)
class Sample:
    """One validated RTDE data package."""

    timestamp: float
    actual_q: tuple[float, ...]
    actual_qd: tuple[float, ...]
    target_q: tuple[float, ...]
    tcp: tuple[float, ...]
    robot_mode: RobotMode
    safety_mode: SafetyMode
    runtime_state: RuntimeState
    received: float = field(default_factory=time.monotonic)


def _vector(value: object) -> tuple[float, ...]:
    if not isinstance(value, tuple) or len(value) != 6:
        raise CodecError("RTDE vectors must have six values")
    return tuple(float(x) for x in value)


def _integer(value: object) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise CodecError("RTDE mode fields must be integers")
    return value


def validate(values: Mapping[str, object], joint_bound: float = 4 * math.pi) -> Sample:
    """A sample from decoded values, or CodecError when a value cannot be right."""
    try:
        q, qd, target, tcp = (
            _vector(values[k]) for k in ("actual_q", "actual_qd", "target_q", "actual_TCP_pose")
        )
        stamp = values["timestamp"]
        if not isinstance(stamp, float):
            raise CodecError("timestamp must be a double")
        robot_mode = RobotMode(_integer(values["robot_mode"]))
        safety_mode = SafetyMode(_integer(values["safety_mode"]))
        runtime_state = RuntimeState(_integer(values["runtime_state"]))
    except (KeyError, ValueError) as exc:
        raise CodecError(f"implausible RTDE sample: {exc}") from exc
    if not all(math.isfinite(x) for x in (stamp, *q, *qd, *target, *tcp)):
        raise CodecError("RTDE sample carries non-finite values")
    if any(abs(x) > joint_bound for x in q + target):
        raise CodecError("RTDE sample has joint values beyond any UR joint range")
    return Sample(stamp, q, qd, target, tcp, robot_mode, safety_mode, runtime_state)


def _exchange(transport: Transport, client: RTDEClient, request: bytes, kind: type[T], timeout: float) -> T:
    """Send one request and return the reply of the given class (text messages and packages skipped)."""
    transport.send(request)
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise DeviceTimeout(f"no RTDE {kind.__name__} within {timeout:.1f} s")
        for msg in client.receive(transport.recv(left)):
            if isinstance(msg, kind):
                return msg


class RTDELink:
    def __init__(
        self,
        connector: Connector,
        host: str,
        port: int,
        frequency: float,
        timeout: float,
        retries: int,
        names: Sequence[str] = RECIPE,
    ) -> None:
        self.connector, self.host, self.port = connector, host, port
        self.frequency, self.timeout, self.retries = frequency, timeout, retries
        self.names = tuple(names)
        self.transport: Transport | None = None
        self.client = RTDEClient()
        self.version: ControllerVersion | None = None
        self.last: Sample | None = None
        self.rejected = 0
        self.reconnects = 0

    def open(self) -> None:
        self.close()
        transport = self.connector(self.host, self.port, self.timeout)
        client = RTDEClient()
        try:
            reply = _exchange(
                transport, client, client.request_protocol_version(), ProtocolVersionReply, self.timeout
            )
            if not reply.accepted:
                raise ProtocolError("controller refused RTDE protocol version 2")
            version = _exchange(
                transport, client, client.request_controller_version(), ControllerVersion, self.timeout
            )
            setup = _exchange(
                transport, client, client.setup_outputs(self.names, self.frequency), SetupReply, self.timeout
            )
            if not setup.ok:
                missing = [n for n, t in zip(self.names, setup.types, strict=True) if t == NOT_FOUND]
                raise ProtocolError(f"controller refused the RTDE output recipe (not found: {missing})")
            start = _exchange(transport, client, client.start(), StartReply, self.timeout)
            if not start.accepted:
                raise ProtocolError("controller refused to start RTDE synchronisation")
        except CodecError as exc:
            transport.close()
            raise ProtocolError(f"RTDE handshake: {exc}") from exc
        except DeviceError:
            transport.close()
            raise
        self.transport, self.client = transport, client
        self.version = version

    def close(self) -> None:
        if self.transport is not None:
            with contextlib.suppress(DeviceError):
                self.transport.send(self.client.pause())
            self.transport.close()
            self.transport = None

    def _feed(self, data: bytes) -> int:
        """Decode bytes; returns how many valid samples they held (the newest kept)."""
        count = 0
        for msg in self.client.receive(data):
            if isinstance(msg, DataPackage):
                try:
                    self.last = validate(msg.values)
                    count += 1
                except CodecError:
                    self.rejected += 1
        return count

    def _read_once(self, packages: int) -> Sample:
        if self.transport is None:
            self.open()
        assert self.transport is not None
        while data := self.transport.recv(0.0):
            self._feed(data)
        deadline = time.monotonic() + self.timeout
        got = 0
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DeviceTimeout(f"no RTDE data package within {self.timeout:.1f} s")
            got += self._feed(self.transport.recv(left))
            if got >= packages:
                assert self.last is not None
                return self.last

    def read(self, strict: bool = False) -> Sample:
        """A sample received after this call; reconnects on a broken stream up to ``retries`` times.

        The first package after the drain may have been sampled just before the call and still be
        on its way; ``strict`` waits for a second one, which the controller sampled after it.
        """
        attempt = 0
        while True:
            try:
                return self._read_once(2 if strict else 1)
            except (CodecError, ConnectionClosed) as exc:
                attempt += 1
                if self.transport is not None:
                    self.transport.close()
                    self.transport = None
                if attempt > self.retries:
                    raise ProtocolError(f"RTDE stream failed {attempt} times: {exc}") from exc
                self.reconnects += 1


class DashboardLink:
    """The dashboard server: ASCII lines on TCP, a ``calsvc.transport.LineClient``. A failed exchange
    (timeout, lost connection) closes the connection, so a late reply can never be taken for the
    answer to the next command, and is tried once more on a new one."""

    def __init__(self, connector: Connector, host: str, port: int, timeout: float) -> None:
        self.client = LineClient(lambda: connector(host, port, timeout), timeout=timeout, retries=1,
                                 name="dashboard", on_connect=self._greeted)

    @staticmethod
    def _greeted(next_line: Callable[[], str]) -> None:
        greeting = next_line()
        if not greeting.startswith("Connected"):
            raise LinkClosed(f"unexpected dashboard greeting {greeting!r}")

    def open(self) -> None:
        self.client.open()

    def close(self) -> None:
        self.client.close()

    def request(self, command: str, argument: str = "") -> str:
        """One reply line."""
        try:
            line = dashboard.encode_command(command, argument).decode("ascii").rstrip("\n")
        except CodecError as exc:
            raise ProtocolError(f"dashboard: {exc}") from exc
        return self.client.ask(line)


def send_script(connector: Connector, host: str, port: int, timeout: float, script: str) -> None:
    """Send a program and half-close; then read (and drop) the state messages the interface streams
    until it closes too, so closing never resets a connection with the program still unread."""
    transport = connector(host, port, timeout)
    try:
        transport.send(script.encode("utf-8"))
        transport.finish()
        deadline = time.monotonic() + min(timeout, 1.0)
        while (left := deadline - time.monotonic()) > 0:
            transport.recv(left)
    except (DeviceTimeout, ConnectionClosed):
        pass
    finally:
        transport.close()


def read_kinematics(connector: Connector, host: str, port: int, timeout: float) -> KinematicsInfo:
    """Wait for a robot-state message carrying kinematics info on the primary interface."""
    transport = connector(host, port, timeout)
    decoder = PrimaryDecoder()
    deadline = time.monotonic() + timeout
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DeviceTimeout(f"no kinematics info on port {port} within {timeout:.1f} s")
            try:
                messages = decoder.feed(transport.recv(left))
            except CodecError as exc:
                raise ProtocolError(f"primary interface: {exc}") from exc
            for msg in messages:
                if isinstance(msg, RobotState):
                    info = msg.find(KinematicsInfo)
                    if isinstance(info, KinematicsInfo):
                        return info
    finally:
        transport.close()
