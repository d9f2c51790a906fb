"""Byte transports: calsvc.transport's TCP for real controllers, scripted fakes in tests."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from calsvc.transport import LinkClosed as ConnectionClosed
from calsvc.transport import TcpTransport


class Transport(Protocol):
    def send(self, data: bytes) -> None: ...

    def recv(self, timeout: float) -> bytes:
        """Bytes that arrived; with timeout 0, b"" when none are waiting. DeviceTimeout when none
        arrive within a positive timeout; ConnectionClosed at end of stream."""
        ...

    def finish(self) -> None:
        """Signal the end of what this side sends (TCP half-close); reading still works."""
        ...

    def close(self) -> None: ...


Connector = Callable[[str, int, float], Transport]
__all__ = ["ConnectionClosed", "Connector", "TcpTransport", "Transport", "tcp_connector"]


def tcp_connector(host: str, port: int, timeout: float) -> Transport:
    return TcpTransport.open(host, port, timeout)
